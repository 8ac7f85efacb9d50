"""`abs-hil diag`: a UDS tester (udsoncan over ISO-TP) for the ECU on any rig bus.

    abs-hil diag [--bus SPEC] list                      # DIDs, DTCs and routines of dbc/abs_diag.toml (no bus)
    abs-hil diag [--bus SPEC] dtc [--mask 0x2F] [--details]
    abs-hil diag [--bus SPEC] clear [--dtc 0x403131]
    abs-hil diag [--bus SPEC] read NAME|0xDID ...       # e.g. slip mu_hat ecu_mode part_number 0xD106
    abs-hil diag [--bus SPEC] write NAME VALUE          # calibration: extended session + SecurityAccess + write
    abs-hil diag [--bus SPEC] routine ramp PEAK_NM RAMP_MS   # actuator test (standstill only)
    abs-hil diag [--bus SPEC] reset [hard|soft]

``--fd``: the ECU runs with ``[can] fd = true``, so its ISO-TP link is on the DBC's CAN FD frames (DiagReqPhysFd /
DiagRespFd, 64-byte frames); the bus must carry FD frames. ``--bus`` takes what ``abs-hil run --bus`` takes (``remote:ws://127.0.0.1:PORT/``, ``socketcan:vcan0``); without
it the rig's default (python-can's CAN_INTERFACE/CAN_CHANNEL, $ABS_REMOTE_URL, vcan0, else the remote server on
its default port 54701). Writes and routines need the ECU's SecurityAccess secret (``--secret``, default
$ABS_DIAG_SECRET_FILE, else ~/.config/abs-hil/diag_secret, mode 0600). Exit codes: 0 done, 1 negative response
from the ECU, 2 bad input, 3 no answer / bus unavailable.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("diag", help="UDS tester: read/clear DTCs, read DIDs, write calibration (udsoncan)")
    p.add_argument("--bus", default=None, help="bus spec as for `abs-hil run --bus` (default: the rig's default)")
    p.add_argument("--secret", type=Path, default=None, help="SecurityAccess secret file of the ECU (0600)")
    p.add_argument("--timeout-s", type=float, default=2.0, help="P2 timeout per request (s)")
    p.add_argument("--fd", action="store_true",
                   help="the bus is CAN FD and the ECU's [can] fd = true: ISO-TP on its 64-byte FD frames")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    s = p.add_subparsers(dest="diag_command", metavar="ACTION")
    s.add_parser("list", help="what the diagnostic description defines (no bus)")
    d = s.add_parser("dtc", help="DTCs matching a status mask")
    d.add_argument("--mask", type=lambda x: int(x, 0), default=0x2F,
                   help="status mask (default 0x2F: failed now, this cycle, pending, confirmed, since clear)")
    d.add_argument("--details", action="store_true", help="with snapshot and extended data")
    c = s.add_parser("clear", help="ClearDiagnosticInformation")
    c.add_argument("--dtc", type=lambda x: int(x, 0), default=0xFFFFFF, help="one DTC (default: all)")
    r = s.add_parser("read", help="ReadDataByIdentifier")
    r.add_argument("dids", nargs="+", help="DID names or numbers (0x....)")
    w = s.add_parser("write", help="write a calibration value (session + security + write + read back)")
    w.add_argument("name", help="calibration DID name, e.g. target_slip, lambda_1, gamma")
    w.add_argument("value", type=float)
    rt = s.add_parser("routine", help="RoutineControl: actuator test")
    rt.add_argument("which", choices=("ramp",))
    rt.add_argument("peak_nm", type=float)
    rt.add_argument("ramp_ms", type=int)
    e = s.add_parser("reset", help="ECUReset")
    e.add_argument("kind", choices=("hard", "soft"), nargs="?", default="hard")
    p.set_defaults(func=run)


def _out(args, text: str, data) -> None:
    print(json.dumps(data, indent=2, default=str) if args.json else text)


def _list(args, d) -> int:
    rows = {"dids": [{"id": f"0x{x.id:04X}", "name": x.name, "kind": x.kind,
                      "fields": [f"{f.name} {f.type}" + (f" x{f.scale:g}" if f.scale != 1 else "") +
                                 (f" {f.unit}" if f.unit else "") for f in x.fields]} for x in d.dids.values()],
            "dtcs": [{"number": f"0x{x.number:06X}", "name": x.name, "text": x.text} for x in d.dtcs.values()],
            "routines": [{"id": f"0x{x.id:04X}", "name": x.name, "text": x.text} for x in d.routines.values()]}
    lines = [f"diagnostic description {d.path}", "DIDs:"]
    lines += [f"  {r['id']} {r['name']:<18} {r['kind']:<15} {', '.join(r['fields'])}" for r in rows["dids"]]
    lines += ["DTCs:"] + [f"  {r['number']} {r['name']:<24} {r['text']}" for r in rows["dtcs"]]
    lines += ["routines:"] + [f"  {r['id']} {r['name']}: {r['text']}" for r in rows["routines"]]
    _out(args, "\n".join(lines), rows)
    return 0


def _status_text(status: int) -> str:
    names = ("testFailed", "testFailedThisOperationCycle", "pending", "confirmed", "testNotCompletedSinceLastClear",
             "testFailedSinceLastClear", "testNotCompletedThisOperationCycle", "warningIndicator")
    return ", ".join(n for i, n in enumerate(names) if status >> i & 1) or "-"


def run(args) -> int:
    from can import CanError
    from udsoncan.exceptions import NegativeResponseException, TimeoutException

    from ecu.comms.can_fd import FdBusError
    from ecu.diag.description import DescriptionError, load_description
    from ecu.diag.security import SecretError, load_secret

    def err(msg: str, code: int) -> int:
        print(f"abs-hil diag: error: {msg}", file=sys.stderr)
        return code

    try:
        d = load_description()
    except DescriptionError as exc:
        return err(str(exc), 2)
    if args.diag_command is None:
        return err("expected an action: list, dtc, clear, read, write, routine, reset (abs-hil diag -h)", 2)
    if args.diag_command == "list":
        return _list(args, d)
    needs_secret = args.diag_command in ("write", "routine")
    secret = None
    if needs_secret:
        try:
            secret = load_secret(args.secret)
        except SecretError as exc:
            return err(str(exc), 2)
    if args.diag_command == "read":
        for x in args.dids:
            try:
                int(x, 0) if x.lower().startswith("0x") else d.did_by_name(x)
            except (KeyError, ValueError) as exc:
                return err(str(exc).strip('"'), 2)
    if args.diag_command == "write":
        try:
            did = d.did_by_name(args.name)
        except KeyError as exc:
            return err(str(exc).strip('"'), 2)
        if not did.writable:
            return err(f"{args.name} (DID 0x{did.id:04X}) is not a calibration value; calibration DIDs: "
                       f"{', '.join(d.calibration_dids()[k].name for k in d.calibration_dids())}", 2)
    from plant_hil.nodes import diag_tester as T

    try:
        with T.open_tester(args.bus, secret=secret, p2_timeout_s=args.timeout_s, fd=args.fd) as tester:
            c = tester.client
            cmd = args.diag_command
            if cmd == "dtc":
                found = T.read_dtcs(c, args.mask)
                rows = []
                for number, status in found:
                    row = {"dtc": f"0x{number:06X}", "name": d.dtcs[number].name if number in d.dtcs else "?",
                           "status": f"0x{status:02X}", "status_bits": _status_text(status)}
                    if args.details:
                        det = T.dtc_details(c, d, number)
                        row["snapshot"], row["extended"] = det["snapshot"], det["extended"]
                    rows.append(row)
                text = "\n".join(
                    f"{r['dtc']} {r['name']:<24} status {r['status']} ({r['status_bits']})"
                    + (f"\n    snapshot at first failure: {r['snapshot']}\n    extended data: {r['extended']}"
                       if args.details else "") for r in rows) or f"no DTC matches status mask 0x{args.mask:02X}"
                _out(args, text, rows)
            elif cmd == "clear":
                T.clear_dtcs(c, args.dtc)
                _out(args, "DTC memory cleared" if args.dtc == 0xFFFFFF else f"DTC 0x{args.dtc:06X} cleared",
                     {"cleared": f"0x{args.dtc:06X}"})
            elif cmd == "read":
                ids = [int(x, 0) if x.lower().startswith("0x") else x for x in args.dids]
                values = T.read_dids(c, d, ids)
                _out(args, "\n".join(f"{k} = {v}" for k, v in values.items()), values)
            elif cmd == "write":
                back = T.write_calibration(c, d, args.name, args.value)
                _out(args, f"{args.name} = {back} (written, read back; the controller uses it from the next cycle)",
                     {args.name: back})
            elif cmd == "routine":
                T.unlock(c, d)
                rid = next(iter(d.routines))
                r = d.routines[rid]
                c.start_routine(rid, r.pack(r.start, (args.peak_nm, args.ramp_ms)))
                _out(args, f"routine 0x{rid:04X} {r.name} started", {"started": f"0x{rid:04X}"})
            elif cmd == "reset":
                c.ecu_reset(0x01 if args.kind == "hard" else 0x03)
                _out(args, f"ECU {args.kind} reset", {"reset": args.kind})
    except NegativeResponseException as exc:
        resp = exc.response
        return err(f"the ECU answered {resp.code_name} (NRC 0x{resp.code:02X}) to service "
                   f"{resp.service.get_name() if resp.service else '?'}", 1)
    except TimeoutException as exc:
        return err(f"no answer from the ECU on bus {args.bus or 'default'} ({exc}); is `abs-ecu` running on that bus?", 3)
    except FdBusError as exc:  # --fd on a bus that cannot carry FD frames: the message names the fix
        return err(str(exc), 2)
    except (OSError, ConnectionError) as exc:
        return err(f"bus {args.bus or 'default'}: {exc}", 3)
    except CanError as exc:  # the bus (python-can's error tree, ecu.comms.errors.BusError included)
        return err(f"bus {args.bus or 'default'}: {exc}", 3)
    except ValueError as exc:  # e.g. a value the description cannot encode
        return err(str(exc), 2)
    return 0
