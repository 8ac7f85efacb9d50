"""Build the dashboard recording of a finished run folder, and open it (backs ``abs-hil view DIR``).

A run folder holds ``trace.csv`` (one row per 1 ms control cycle, data-contract header) or ``trace.mf4`` (the
same columns as MF4 channels, ``abs-hil run --trace-format mf4``; the CSV is read where both exist) and
``summary.json`` (``switches``, ``switch_events``, ``model_bank_mu``). The recording goes to ``DIR/dashboard.rrd``.

``write_synthetic_run`` makes a small plausible run folder for tests and screenshots until the offline runner's
output is available; it is not a simulation.

Usage: ``python -m plant_hil.dashboard.from_trace DIR [--view auto|spawn|serve|none] [--synthetic]``
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from plant_hil.dashboard import recorder as _rec
from plant_hil.dashboard import viewer as _viewer

logger = logging.getLogger(__name__)

TRACE_FILE = "trace.csv"
MF4_TRACE_FILE = "trace.mf4"
SUMMARY_FILE = "summary.json"
RRD_FILE = "dashboard.rrd"

#: The data contract's trace.csv header (timing columns optional, after these).
TRACE_COLUMNS: tuple[str, ...] = (
    "time_s", "slip", "slip_target", "mu_hat", "mu_true", "V_adaptive", "V_model_1", "V_model_2", "V_model_3",
    "V_model_4", "active_model", "torque_cmd_nm", "torque_applied_nm", "wheel_speed_radps",
    "wheel_linear_speed_mps", "vehicle_speed_mps", "distance_m", "abs_active", "ecu_mode",
)
TIMING_COLUMNS: tuple[str, ...] = ("wake_lateness_us", "exec_time_us")

#: Rows per send_columns call when replaying a trace (bounds peak memory in the SDK; 10 s at 1 kHz).
REPLAY_BATCH_ROWS = 10_000

_BOOL = {"true": 1.0, "false": 0.0, "": math.nan, "nan": math.nan}


def _to_float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        v = _BOOL.get(text.strip().lower())
        if v is None:
            raise
        return v


def trace_file(run_dir: str | os.PathLike[str]) -> Path | None:
    """The run folder's trace: ``trace.csv``, else ``trace.mf4``; None without either."""
    for name in (TRACE_FILE, MF4_TRACE_FILE):
        if (Path(run_dir) / name).exists():
            return Path(run_dir) / name
    return None


def load_trace(run_dir: str | os.PathLike[str]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read ``DIR/trace.csv`` (else ``DIR/trace.mf4``): returns (time_s [s], {column: values}) for every other
    column (channel) in the file."""
    found = trace_file(run_dir)
    if found is not None and found.name == MF4_TRACE_FILE:
        from plant_hil.runs.mf4 import read_trace_mf4  # asammdf: imported only for an MF4 trace

        trace = read_trace_mf4(found)
        return trace.pop("time_s"), trace
    path = Path(run_dir) / TRACE_FILE
    with path.open(newline="") as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ValueError(f"{path}: empty file, expected a header starting with 'time_s'") from None
        if not header or header[0] != "time_s":
            raise ValueError(f"{path}: first column is {header[:1]}, expected 'time_s' (data contract header)")
        rows = []
        for lineno, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise ValueError(f"{path}:{lineno}: {len(row)} fields, header has {len(header)}")
            try:
                rows.append([_to_float(x) for x in row])
            except ValueError as exc:
                raise ValueError(f"{path}:{lineno}: not a number ({exc})") from None
    data = np.array(rows, dtype=np.float64).reshape(-1, len(header))
    return data[:, 0].copy(), {name: data[:, i].copy() for i, name in enumerate(header) if i > 0}


def load_summary(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Read ``DIR/summary.json`` (empty dict if it does not exist)."""
    path = Path(run_dir) / SUMMARY_FILE
    if not path.exists():
        return {}
    with path.open() as f:
        return json.load(f)


def switch_events(summary: dict[str, Any]) -> list[tuple[float, int, int, float]]:
    """Switching events (time_s, from, to, delta_v) from summary.json, sorted by time.

    Uses ``switch_events`` when present; otherwise derives them from ``switches`` ([time_s, model_index], the
    controller starting on model 0) with delta_v unknown (NaN).
    """
    if "switch_events" in summary:
        ev = [(float(e["time_s"]), int(e["from"]), int(e["to"]),
               math.nan if e.get("delta_v") is None else float(e["delta_v"])) for e in summary["switch_events"]]
    else:
        ev, prev = [], 0
        for t, idx in summary.get("switches", []):
            ev.append((float(t), prev, int(idx), math.nan))
            prev = int(idx)
    return sorted(ev, key=lambda e: e[0])


def build_recording(run_dir: str | os.PathLike[str], out_path: str | os.PathLike[str] | None = None, *,
                    viewer: str | None = None, recording_id: str | None = None,
                    batch_rows: int = REPLAY_BATCH_ROWS) -> Path:
    """Write the dashboard recording of a finished run to ``out_path`` (default ``DIR/dashboard.rrd``).

    Returns the .rrd path. ``viewer`` as in :class:`~plant_hil.dashboard.recorder.DashboardRecorder`.
    """
    run_dir = Path(run_dir)
    out = Path(out_path) if out_path is not None else run_dir / RRD_FILE
    time_s, columns = load_trace(run_dir)
    summary = load_summary(run_dir)
    rid = recording_id or run_dir.resolve().name
    from plant_hil.dashboard.four_wheel import is_four_wheel_trace, write_recording4w

    if is_four_wheel_trace(columns):  # a four-wheel run: its own views (plant_hil.dashboard.four_wheel)
        radius = (summary.get("abs4w") or {}).get("car", {}).get("wheel_radius_m")
        return write_recording4w(run_dir, out, columns, time_s, wheel_radius_m=radius, recording_id=rid)
    bank = summary.get("model_bank_mu", _rec.MODEL_BANK_MU)
    with _rec.DashboardRecorder("abs_hil", rid, out, viewer=viewer, model_bank_mu=bank) as dash:
        for start in range(0, max(len(time_s), 1), batch_rows):
            sl = slice(start, start + batch_rows)
            dash.log_columns(time_s[sl], {k: v[sl] for k, v in columns.items()})
        dash.log_switches(switch_events(summary))
    return out


#: Recording built from trace.csv when the run folder already has a (bus) dashboard.rrd.
TRACE_RRD_FILE = "dashboard_trace.rrd"
VIEW_MODES = ("auto", "spawn", "serve", "none")


def ensure_recording(run_dir: str | os.PathLike[str], *, from_trace: bool = False) -> tuple[Path, str]:
    """The recording to open for a run folder, built from its trace where needed: (path, how it was found).

    ``DIR/dashboard.rrd`` (written live by the bus dashboard, or built here earlier) is opened as is; a run
    without one (an offline ``abs-hil simulate`` run) gets it built from ``trace.csv``. ``from_trace`` always
    (re)builds from ``trace.csv``, into ``DIR/dashboard_trace.rrd`` if ``DIR/dashboard.rrd`` exists (a bus
    recording is never overwritten). ``trace.csv`` stands for the run's trace, ``trace.mf4`` where it has no CSV
    (``trace_file``). Raises FileNotFoundError when there is nothing to open or build from.
    """
    run_dir = Path(run_dir)
    rrd, trace = run_dir / RRD_FILE, trace_file(run_dir)
    if rrd.exists() and not from_trace:
        return rrd, "recording"
    if trace is None:
        raise FileNotFoundError(f"{run_dir}: no {RRD_FILE} and no {TRACE_FILE} or {MF4_TRACE_FILE}: is it a run "
                                "folder (abs-hil run / abs-hil simulate --out DIR)?")
    out = run_dir / (TRACE_RRD_FILE if rrd.exists() else RRD_FILE)
    build_recording(run_dir, out)
    return out, f"built from {trace.name}"


def open_recording(rrd: str | os.PathLike[str], mode: str = "auto", *, serve_for_s: float | None = None,
                   say=None) -> int:
    """Show a recording: ``spawn`` a native viewer (needs a display; returns when its window closes), ``serve``
    it on a web viewer bound to 127.0.0.1 (URL printed; until Ctrl-C or ``serve_for_s``), ``auto`` picks
    spawn when a display exists, ``none`` does nothing. Returns a process exit code."""
    say = say or logger.info
    if mode not in VIEW_MODES:
        raise ValueError(f"mode={mode!r}: expected one of {', '.join(VIEW_MODES)}")
    rrd = Path(rrd)
    if mode == "none":
        return 0
    _viewer.ensure_analytics_disabled()
    if mode == "auto":
        mode = "spawn" if _viewer.display_available() else "serve"
        if mode == "serve":
            say("no display (DISPLAY/WAYLAND_DISPLAY unset): serving a web viewer instead")
    exe = _viewer.rerun_executable()
    if mode == "spawn":
        if not _viewer.display_available():
            say("--viewer spawn needs a display (DISPLAY/WAYLAND_DISPLAY unset); use --viewer serve")
            return 2
        # The viewer's own gRPC server must not listen on all interfaces.
        port = _viewer.free_loopback_port()
        return subprocess.call([exe, "--bind", "127.0.0.1", "--port", str(port), str(rrd)],
                               stdin=subprocess.DEVNULL, env=_viewer.subprocess_env())
    gport, wport = _viewer.free_loopback_port(), _viewer.free_loopback_port()
    proc = _viewer.start_rerun_process(["--serve-web", "--bind", "127.0.0.1", "--port", str(gport),
                                     "--web-viewer-port", str(wport), str(rrd)], wport, "rerun web viewer")
    if proc is None:
        return 1
    print(f"open {_viewer.web_viewer_url(wport, gport)}  (Ctrl-C to stop)", flush=True)
    try:
        deadline = None if serve_for_s is None else time.monotonic() + serve_for_s
        while proc.poll() is None and (deadline is None or time.monotonic() < deadline):
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        _viewer.stop_process(proc)
    return 0


def view_run(run_dir: str | os.PathLike[str], mode: str = "auto", *, rebuild: bool = False,
             serve_for_s: float | None = None) -> int:
    """``abs-hil view DIR``: :func:`ensure_recording` then :func:`open_recording`."""
    try:
        rrd, how = ensure_recording(run_dir, from_trace=rebuild)
    except FileNotFoundError as exc:
        print(f"abs-hil view: {exc}", file=sys.stderr)
        return 2
    print(f"abs-hil view: {rrd} ({how})", file=sys.stderr)
    return open_recording(rrd, mode, serve_for_s=serve_for_s,
                          say=lambda m: print(f"abs-hil view: {m}", file=sys.stderr))


# ---------------------------------------------------------------------------------------------------------------
# Synthetic run (tests, screenshots)


def write_synthetic_run(run_dir: str | os.PathLike[str], *, duration_s: float = 2.0, dt_s: float = 1e-3,
                        with_timing: bool = True, seed: int = 1) -> dict[str, Any]:
    """Write a plausible ``trace.csv`` + ``summary.json`` into ``run_dir``; return the summary written.

    Road: mu_H 0.9, dropping to 0.2 on [30 %, 70 %) of the run. The estimator is not excited for the first 20 ms
    (V_* NaN). Switches: 0 -> 4 at 5 %, 4 -> 1 shortly after the drop, 1 -> 4 shortly after the recovery.
    Row count = round(duration_s / dt_s).
    """
    rng = np.random.default_rng(seed)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    n = int(round(duration_s / dt_s))
    t = np.arange(n) * dt_s
    bank = list(_rec.MODEL_BANK_MU)
    t_drop, t_rise = 0.3 * duration_s, 0.7 * duration_s
    mu_true = np.where((t >= t_drop) & (t < t_rise), 0.2, 0.9)
    tau = 0.05
    mu_hat = np.empty(n)
    m = 0.5
    for k in range(n):  # first-order tracking of the true road
        m += dt_s / tau * (mu_true[k] - m)
        mu_hat[k] = m
    slip_target = np.full(n, 0.18)
    slip = np.clip(slip_target + 0.02 * np.sin(2 * np.pi * 8 * t) + 0.005 * rng.standard_normal(n), 0, 1)
    g, v0, r = 9.81, 40.0, 0.344
    vehicle = np.maximum(v0 - np.cumsum(mu_hat * g * dt_s), 0.0)
    wheel_lin = vehicle * (1 - slip)
    distance = np.cumsum(vehicle * dt_s)
    torque_cmd = 273 * g * r * mu_true * (1 + 0.1 * np.sin(2 * np.pi * 8 * t))
    torque_applied = np.empty(n)
    a = 0.0
    for k in range(n):  # 10 ms actuator lag
        a += dt_s / 0.01 * (torque_cmd[k] - a)
        torque_applied[k] = a
    events = [(round(0.05 * duration_s, 3), 0, 4), (round(t_drop + 0.04, 3), 4, 1), (round(t_rise + 0.04, 3), 1, 4)]
    active = np.zeros(n)
    for te, _, to in events:
        active[t >= te] = to
    cols: dict[str, np.ndarray] = {
        "time_s": t, "slip": slip, "slip_target": slip_target, "mu_hat": mu_hat, "mu_true": mu_true,
    }
    v_ad = 0.5 * (mu_hat - mu_true) ** 2 + 1e-4
    cols["V_adaptive"] = v_ad
    for i, mu in enumerate(bank, start=1):
        cols[f"V_model_{i}"] = 0.5 * (mu - mu_true) ** 2 + 2e-4 * i
    not_excited = t < 0.02
    for name in ("V_adaptive", "V_model_1", "V_model_2", "V_model_3", "V_model_4"):
        cols[name] = np.where(not_excited, np.nan, cols[name])
    cols.update({
        "active_model": active, "torque_cmd_nm": torque_cmd, "torque_applied_nm": torque_applied,
        "wheel_speed_radps": wheel_lin / r, "wheel_linear_speed_mps": wheel_lin, "vehicle_speed_mps": vehicle,
        "distance_m": distance, "abs_active": (t >= 0.02).astype(float),
        "ecu_mode": np.where(t < 0.01, 0.0, 1.0),
    })
    if with_timing:
        cols["wake_lateness_us"] = np.abs(30 + 15 * rng.standard_normal(n))
        cols["exec_time_us"] = np.abs(40 + 5 * rng.standard_normal(n))
    names = list(TRACE_COLUMNS) + (list(TIMING_COLUMNS) if with_timing else [])
    with (run_dir / TRACE_FILE).open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for k in range(n):
            w.writerow([repr(float(cols[c][k])) for c in names])

    def v_at(i: int, k: int) -> float:
        name = "V_adaptive" if i == 0 else f"V_model_{i}"
        return float(cols[name][k])

    switch_ev = []
    for te, frm, to in events:
        k = int(np.searchsorted(t, te))
        dv = v_at(to, k) - v_at(frm, k)
        switch_ev.append({"time_s": te, "from": frm, "to": to, "delta_v": None if math.isnan(dv) else dv})
    summary = {"switches": [[te, to] for te, _, to in events], "switch_events": switch_ev, "model_bank_mu": bank,
               "synthetic": True}
    (run_dir / SUMMARY_FILE).write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m plant_hil.dashboard.from_trace", description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--view", choices=VIEW_MODES, default="none")
    p.add_argument("--rebuild", action="store_true", help="rebuild the recording from trace.csv")
    p.add_argument("--synthetic", action="store_true", help="first write a synthetic run into RUN_DIR")
    p.add_argument("--serve-for", type=float, default=None, metavar="S", help="stop serving after S seconds")
    a = p.parse_args(argv)
    if a.synthetic:
        write_synthetic_run(a.run_dir)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    return view_run(a.run_dir, a.view, rebuild=a.rebuild or a.synthetic, serve_for_s=a.serve_for)


if __name__ == "__main__":
    sys.exit(main())
