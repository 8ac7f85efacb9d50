"""`abs-hil sweep-latency SCENARIO.toml --latency-ms 0,1,2,5,10`: IAE and stopping distance against loop latency.

Lockstep runs with a fixed delay injected by the rig (plant_hil.nodes.link_faults), for ACS and ACM; one figure.
A four-wheel scenario sweeps the four-wheel rig's paths (offline: the command path only).
"""

from __future__ import annotations

import sys
from pathlib import Path

from plant_hil.cli.run_output import check_out_dir
from plant_hil.jitter.latency_sweep import PATHS, run_sweep


def _latencies(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--latency-ms: comma-separated numbers in ms, e.g. 0,1,2,5,10 (got {text!r})") from None
    if not vals or any(v < 0 or v != v for v in vals):
        raise ValueError(f"--latency-ms: one or more delays >= 0 ms (got {text!r})")
    return vals


def register(sub) -> None:
    p = sub.add_parser("sweep-latency", help="IAE and stopping distance against injected loop latency (ACS, ACM)")
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    p.add_argument("--latency-ms", default="0,1,2,5,10", help="total injected delays, ms (default 0,1,2,5,10)")
    p.add_argument("--path", choices=PATHS, default="command",
                   help="where the delay goes: command (BrakeCmd, default), sensor (WheelSpeed) or split")
    p.add_argument("--controllers", default="acs,acm", help="comma list of acs, acm")
    p.add_argument("--backend", choices=("remote", "offline"), default="remote",
                   help="remote: two processes in lockstep on the bus (reference); offline: FaultyLink, approximate "
                        "(four-wheel scenarios: the command path only, equal to the bus)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<scenario>-latency-sweep)")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        lats = _latencies(args.latency_ms)
    except ValueError as exc:
        print(f"abs-hil sweep-latency: error: {exc}", file=sys.stderr)
        return 2
    ctrls = [c.strip() for c in args.controllers.split(",") if c.strip()]
    if not ctrls or any(c not in ("acs", "acm") for c in ctrls):
        print(f"abs-hil sweep-latency: error: --controllers: acs and/or acm (got {args.controllers!r})", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"{args.scenario.stem}-latency-sweep"
    problem = check_out_dir(out)
    if problem:
        print(f"abs-hil sweep-latency: error: {problem}", file=sys.stderr)
        return 2
    doc = run_sweep(args.scenario, lats, out, controllers=ctrls, path=args.path, backend=args.backend,
                    progress=lambda m: print(m, flush=True))
    # four wheels: no slip IAE, the stop over the four-wheel physical limit instead
    key, head = ("iae", "IAE") if doc.get("vehicle") != "four_wheel" else ("ratio_to_limit", "/lim")
    print(f"{'latency ms':>10}  " + "  ".join(f"{c.upper() + ' ' + head:>9}  {c.upper() + ' stop m':>10}"
                                            for c in ctrls))
    for lat in lats:
        row = []
        for c in ctrls:
            p = next(p for p in doc["points"] if p["controller"] == c and p["latency_ms"] == lat)
            stop = f"{p['stop_distance_m']:.2f}" if p["stop_distance_m"] is not None else "no stop"
            merit = f"{p[key]:9.4f}" if p[key] is not None else f"{'-':>9}"
            row.append(f"{merit}  {stop:>10}")
        print(f"{lat:>10g}  " + "  ".join(row))
    print(f"-> {out}/ (sweep.json, latency_sweep.png)")
    return 0
