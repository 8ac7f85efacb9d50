#!/usr/bin/env python3
"""Regenerate docs/dashboard.png headless from a run's dashboard recording.

Path used: the native Rerun viewer in headless mode (no window, software Vulkan through Mesa's llvmpipe), its
gRPC server bound to 127.0.0.1, driven by ``rerun.experimental.ViewerClient.take_screenshot()``.

Needs (Debian 12): ``apt-get install -y --no-install-recommends mesa-vulkan-drivers`` (pulls libvulkan1).

    python tools/dashboard_screenshot.py RUN_DIR            # uses RUN_DIR/dashboard.rrd (built if missing)
    python tools/dashboard_screenshot.py RUN.rrd -o out.png
    python tools/dashboard_screenshot.py /tmp/synth --synthetic   # writes a synthetic run first

Every wait is bounded (``--timeout``); the viewer process is always stopped; nothing listens beyond loopback.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from plant_hil.dashboard import from_trace  # noqa: E402
from plant_hil.dashboard import recorder as rec  # noqa: E402
from plant_hil.dashboard.blueprint import build_blueprint  # noqa: E402

DEFAULT_OUT = REPO / "docs" / "dashboard.png"


def _screenshot_blueprint_file(rrd: Path, tmp: Path) -> Path | None:
    """An .rbl with the side panels hidden, for the recording's application id (None if it cannot be read)."""
    try:
        from rerun.chunk import RrdReader

        recs = RrdReader(rrd).recordings()
    except Exception:  # an unreadable file shows up as a viewer error later; the screenshot still works
        return None
    if not recs:
        return None
    path = tmp / "screenshot.rbl"
    build_blueprint(collapse_panels=True).save(recs[0].application_id, str(path))
    return path


def take(rrd: Path, out: Path, *, size: str = "1920x1200", timeout_s: float = 90.0, settle_s: float = 8.0) -> Path:
    """Open ``rrd`` in a headless native viewer on 127.0.0.1 and write its screenshot to ``out`` (PNG)."""
    from rerun.experimental import ViewerClient

    rec.ensure_analytics_disabled()
    deadline = time.monotonic() + timeout_s
    with tempfile.TemporaryDirectory(prefix="dash_shot_") as tmpdir:
        inputs = [str(rrd)]
        rbl = _screenshot_blueprint_file(rrd, Path(tmpdir))
        if rbl is not None:
            inputs.append(str(rbl))
        port = rec.free_loopback_port()
        proc = rec.start_rerun_process(
            ["--headless", "--bind", "127.0.0.1", "--port", str(port), "--window-size", size,
             "--hide-welcome-screen", "--threads", "1", *inputs],
            port, "headless rerun viewer", timeout_s=max(1.0, deadline - time.monotonic()))
        if proc is None:
            raise RuntimeError("headless viewer did not start: is mesa-vulkan-drivers installed? "
                               "(apt-get install -y --no-install-recommends mesa-vulkan-drivers)")
        try:
            client = ViewerClient(rec.grpc_url(port))  # every call is bounded (15 s) by the client itself
            while time.monotonic() < deadline:  # wait for the recording to finish loading
                state = client.get_state()
                if state.recordings and not state.loading:
                    break
                time.sleep(0.25)
            else:
                raise TimeoutError(f"viewer did not finish loading {rrd} within {timeout_s:.0f} s")
            rec_state = state.recordings[0]
            for tl in rec_state.timelines:  # park the time cursor at the end, paused
                if tl.name == rec.TIMELINE:
                    client.set_time(tl.name, duration=np.timedelta64(int(tl.end), "ns"), play_state="paused")
            time.sleep(settle_s)  # let the plots lay out and the start-up notifications (~5-8 s) fade
            png = client.take_screenshot()
        finally:
            rec.stop_process(proc)
    if not png.startswith(b"\x89PNG"):
        raise RuntimeError("viewer returned something that is not a PNG")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("source", type=Path, help="a run folder (uses/builds dashboard.rrd) or an .rrd file")
    p.add_argument("-o", "--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--size", default="1920x1200", help="viewer size in logical points, WxH")
    p.add_argument("--timeout", type=float, default=90.0, help="overall bound on the viewer [s]")
    p.add_argument("--synthetic", action="store_true", help="write a synthetic run into SOURCE first")
    a = p.parse_args(argv)
    src: Path = a.source
    if a.synthetic:
        from_trace.write_synthetic_run(src, duration_s=7.0)
        from_trace.build_recording(src)
    if src.is_dir():
        rrd = src / from_trace.RRD_FILE
        if not rrd.exists():
            from_trace.build_recording(src)
    else:
        rrd = src
    t0 = time.monotonic()
    out = take(rrd, a.out, size=a.size, timeout_s=a.timeout)
    print(f"wrote {out} ({out.stat().st_size} bytes) in {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
