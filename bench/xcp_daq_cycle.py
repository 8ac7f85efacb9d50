"""What XCP DAQ adds to one four-channel ECU cycle, and where it goes: a cycle profile in one process.

The four-channel ECU (with its diagnostics node and XCP slave) runs ``paper_4w`` in lockstep on the in-process
link (plant_hil.runs.inprocess.LockstepBus), and sends every frame of its cycle on a real ``unixdgram`` bus, as
the real-time ECU does, to two listeners in processes of their own that drain their sockets: a "vehicle" whose
filters take BrakePressureCmd and a "master" whose filters take XcpRes (what pyxcp sets). Timed per cycle
(perf_counter, and the thread's processor time, which a preemption does not inflate): the cycle and its sends. Runs alternate without DAQ and with the acceptance configuration (2 x 16
bit on the 1 ms event, 8 x 16 bit on the 10 ms event, timestamps on; ecu.xcp.bus_budget.ISSUE_DAQ), configured
straight on the slave's DAQ processor; then one run with DAQ under cProfile, its top functions by own time.

Usage: .venv/bin/python bench/xcp_daq_cycle.py [--rounds 3] [--profile-top 15] [--json F] [--master-rx-poll-s 0.002]
       [--pace-s 0.001] [--interleave] [--fresh-dtos]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))

from ecu.app4w import FourWheelEcuApplication  # noqa: E402
from ecu.build4w import four_wheel_ecu  # noqa: E402
from ecu.comms import dbc  # noqa: E402
from ecu.comms.bus import open_bus, shutdown_quietly  # noqa: E402
from ecu.diag.config import DiagConfig  # noqa: E402
from ecu.diag.description import load_description  # noqa: E402
from ecu.diag.node import DiagNode  # noqa: E402
from ecu.diag.nvm import NvmStore  # noqa: E402
from ecu.xcp.memory import MemoryImage  # noqa: E402
from plant_hil.nodes.vehicle4w_node import VehicleNode4W  # noqa: E402
from plant_hil.nodes.vehicle_runtime import run_lockstep  # noqa: E402
from plant_hil.runs.inprocess import LockstepBus  # noqa: E402
from plant_hil.testing.xcp_daq import program_daq  # noqa: E402
from plant_hil.vehicle.scenario import resolve_scenario_path  # noqa: E402
from plant_hil.vehicle.scenario4w import load_scenario4w  # noqa: E402

_perf = time.perf_counter_ns
_cpu = time.thread_time_ns
_DRAIN = ("import sys, select\nsys.path.insert(0, {repo!r})\nfrom ecu.comms.bus import open_bus\n"
          "from ecu.comms import dbc\nbus = open_bus({spec!r}, can_filters=dbc.can_filters({frame!r}))\n"
          "print('up', flush=True)\n"
          "while not select.select([sys.stdin], [], [], 0)[0]:\n    bus.recv(0.05)\nbus.shutdown()\n")


class TimedLink(LockstepBus):
    """The in-process link; each ECU cycle timed with its frames sent on ``out`` (a real bus)."""

    def __init__(self, app, out, capacity: int, pace_s: float = 0.0) -> None:
        super().__init__(app, dbc.can_filters(*FourWheelEcuApplication.rx_frames, "LockstepTick"),
                         dbc.can_filters("BrakePressureCmd"), channel="bench")
        self._pace_ns = round(pace_s * 1e9)  # > 0: one cycle per pace_s at most (the bus's real rate)
        self._next_ns = 0
        self.daq_on = np.zeros(capacity, dtype=bool)  # per timed cycle: did its DAQ lists run
        self._lists: list = []  # --interleave: the started lists, stopped and started again every 10 cycles
        app.status_frames = True  # the real-time ECU sends its broadcasts
        self._out_send = out.send
        self.ns = np.zeros(capacity, dtype=np.int64)
        self.cpu_ns = np.zeros(capacity, dtype=np.int64)  # the thread's processor time: without preemptions
        self.n = 0

    def interleave(self) -> None:
        """From now on the started DAQ lists run in blocks of 10 cycles, every other block (each block holds one
        10 ms event), so that one run times cycles with and without DAQ under the same load."""
        self._lists = list(self.app.diag.xcp.daq.running)

    def _send_both(self, msg) -> None:
        self._out_send(msg)
        self._to_vehicle(msg)

    def send(self, msg, timeout=None):
        fid = msg.arbitration_id
        if fid != self._tick_id or fid not in self._to_ecu:
            super().send(msg, timeout)
            return
        if self._pace_ns:
            now = _perf()
            if now < self._next_ns:
                time.sleep((self._next_ns - now) / 1e9)
            self._next_ns = max(now, self._next_ns) + self._pace_ns
        daq = self.app.diag.xcp.daq
        if self._lists and self.app.cycle_count % 10 == 0:
            on = (self.app.cycle_count // 10) % 2 == 1
            for lst in self._lists:  # no recompilation: the plans of START stay
                if on:
                    daq._start(lst)
                else:
                    daq._stop(lst)
        c0, t0 = _cpu(), _perf()
        self.app.run_cycle(self._send_both)
        t1, c1 = _perf(), _cpu()
        if self.n < len(self.ns):
            self.ns[self.n] = t1 - t0
            self.cpu_ns[self.n] = c1 - c0
            self.daq_on[self.n] = bool(daq.running)
            self.n += 1


def start_daq(app, reuse: bool = True) -> None:
    """The acceptance configuration on the slave's DAQ processor (what pyxcp's DAQ setup commands build).
    ``reuse``: one frame per ODT refilled at each event, as the ECU process runs it (False: a fresh frame per
    DTO, the slave's default)."""
    q = {m.name: m for m in MemoryImage(app, load_description(), {}).measurements}
    wheels = ("fl", "fr", "rl", "rr")
    fast = [q["reference_speed_mps"], q["mu_hat_fl"]]
    slow = [q[f"slip_{w}"] for w in wheels] + [q[f"pressure_cmd_{w}_bar"] for w in wheels]
    daq = app.diag.xcp.daq
    daq.reuse_frames = reuse  # safe here: every frame goes to a unixdgram send, or to the vehicle if it takes it
    odts = [[fast], [slow[:2], slow[2:5], slow[5:]]]  # 7 bytes each with PID (and timestamp in the first)
    program_daq(daq, odts)


def one_run(bus_spec: str, daq: bool, folder: Path, profile: cProfile.Profile | None = None,
            pace_s: float = 0.0, interleave: bool = False,
            reuse: bool = True) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    path = resolve_scenario_path("paper_4w")
    sc = load_scenario4w(path)
    app = four_wheel_ecu(path, "acm")
    app.attach_diagnostics(DiagNode(nvm=NvmStore(folder / "nvm"), secret=b"bench" * 4, config=DiagConfig(),
                                    clock=time.monotonic))
    if daq:
        start_daq(app, reuse)
    out = open_bus(bus_spec)
    link = TimedLink(app, out, 20_000, pace_s)
    if interleave:
        link.interleave()
    try:
        if profile is not None:
            profile.enable()
        run_lockstep(VehicleNode4W(sc, link), lambda: False)
    finally:
        if profile is not None:
            profile.disable()
        link.shutdown()
        shutdown_quietly(out)
    return link.ns[:link.n], link.cpu_ns[:link.n], app.diag.xcp.daq.dtos_sent, link.daq_on[:link.n]


def stats(ns: np.ndarray, cpu_ns: np.ndarray) -> dict:
    us = ns / 1e3
    return {"cycles": int(us.size), "p50_us": float(np.percentile(us, 50)), "p90_us": float(np.percentile(us, 90)),
            "p99_us": float(np.percentile(us, 99)), "cpu_p50_us": float(np.percentile(cpu_ns / 1e3, 50))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--profile-top", type=int, default=15)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--master-rx-poll-s", type=float, default=0.0,
                   help="> 0: the XcpRes listener's bus reader empties its socket this often (unixdgram rx_poll_s) "
                        "instead of waiting on it, so that a DTO wakes no one")
    p.add_argument("--pace-s", type=float, default=0.0,
                   help="> 0: at most one ECU cycle per this many s (0.001: the rig's rate, so that the listeners "
                        "see the bus's frame rate and the cycle starts from a sleep); 0: as fast as lockstep goes, "
                        "which sends DTOs several times faster than the rig and fills a polling master's socket")
    p.add_argument("--interleave", action="store_true",
                   help="one run per round, its DAQ lists stopped and started in blocks of 10 cycles: cycles with "
                        "and without DAQ under the same load (and the same vehicle state)")
    p.add_argument("--fresh-dtos", action="store_true",
                   help="a fresh frame per DTO (the slave's default) instead of one per ODT refilled in place (what "
                        "the ECU process runs)")
    a = p.parse_args(argv)
    reuse = not a.fresh_dtos
    folder = Path(tempfile.mkdtemp(prefix="xcp_daq_cycle"))
    spec = f"unixdgram:{folder / 'bus'}"
    poll = f"?rx_queue_size=100000&rx_poll_s={a.master_rx_poll_s}" if a.master_rx_poll_s > 0 else ""
    listeners = [subprocess.Popen([sys.executable, "-c", _DRAIN.format(repo=str(_REPO), spec=spec + opts, frame=f)],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                 for f, opts in (("BrakePressureCmd", ""), ("XcpRes", poll))]
    rows = []
    try:
        for lp in listeners:
            assert lp.stdout is not None and lp.stdout.readline().strip() == "up"
        print(f"load {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; ECU cycle + its sends, us")
        for r in range(max(1, a.rounds)):
            if a.interleave:
                ns, cpu, dtos, flag = one_run(spec, True, folder, pace_s=a.pace_s, interleave=True, reuse=reuse)
                off, off_cpu, on, on_cpu = ns[~flag], cpu[~flag], ns[flag], cpu[flag]
            else:
                off, off_cpu, _, _ = one_run(spec, False, folder, pace_s=a.pace_s)
                on, on_cpu, dtos, _ = one_run(spec, True, folder, pace_s=a.pace_s, reuse=reuse)
            row = {"without": stats(off, off_cpu), "with": stats(on, on_cpu), "dtos": dtos}
            row["p50_ratio"] = row["with"]["p50_us"] / row["without"]["p50_us"]
            row["cpu_p50_ratio"] = row["with"]["cpu_p50_us"] / row["without"]["cpu_p50_us"]
            rows.append(row)
            w, d = row["without"], row["with"]
            print(f"round {r + 1}: without DAQ p50 {w['p50_us']:.1f} p99 {w['p99_us']:.1f} (cpu p50 "
                  f"{w['cpu_p50_us']:.1f}); with DAQ p50 {d['p50_us']:.1f} p99 {d['p99_us']:.1f} (cpu p50 "
                  f"{d['cpu_p50_us']:.1f}; {dtos} DTOs); p50 ratio {row['p50_ratio']:.2f}, cpu {row['cpu_p50_ratio']:.2f}")
        if a.profile_top:
            prof = cProfile.Profile()
            one_run(spec, True, folder, prof, a.pace_s, reuse=reuse)
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(a.profile_top)
            print(s.getvalue())
    finally:
        for lp in listeners:
            if lp.stdin is not None:
                lp.stdin.close()
            lp.wait(10)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
