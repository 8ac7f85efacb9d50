"""`abs-hil view DIR|RUN.rrd [--viewer auto|spawn|serve|none]`: open a finished run's dashboard recording.

A bus run (`abs-hil run ... --dashboard`) leaves DIR/dashboard.rrd; an offline run (`abs-hil simulate`) has only
trace.csv, from which the same dashboard is built (DIR/dashboard.rrd); a run with `--trace-format mf4` has
trace.mf4, read the same way. `--from-trace` rebuilds it from the trace (into DIR/dashboard_trace.rrd when a bus
recording exists; that one is never overwritten). Viewers listen on
127.0.0.1 only; analytics are switched off first.
"""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("view", help="open a finished run's Rerun dashboard (DIR/dashboard.rrd)")
    p.add_argument("source", type=Path, help="a run folder (abs-hil run/simulate --out DIR) or an .rrd file")
    p.add_argument("--viewer", choices=("auto", "spawn", "serve", "none"), default="auto",
                   help="spawn: native viewer (needs a display); serve: web viewer on 127.0.0.1, URL printed, "
                        "until Ctrl-C; auto (default): spawn with a display, else serve; none: only build/locate")
    p.add_argument("--from-trace", action="store_true", help="(re)build the recording from DIR/trace.csv (or DIR/trace.mf4)")
    p.add_argument("--serve-for", type=float, default=None, metavar="S", help="serve: stop after S seconds")
    p.set_defaults(func=run)


def run(args) -> int:
    from plant_hil.dashboard import from_trace

    def say(msg: str) -> None:
        print(f"abs-hil view: error: {msg}", file=sys.stderr)

    src: Path = args.source
    if src.is_file():
        if src.suffix != ".rrd":
            say(f"{src}: expected a run folder or an .rrd file")
            return 2
        rrd, how = src, "recording"
    elif src.is_dir():
        try:
            rrd, how = from_trace.ensure_recording(src, from_trace=args.from_trace)
        except (FileNotFoundError, ValueError) as exc:
            say(str(exc))
            return 2
    else:
        say(f"{src} does not exist")
        return 2
    print(f"{rrd} ({how}, {rrd.stat().st_size / 1e6:.1f} MB)")
    if args.viewer == "none":
        print(f"open it with: abs-hil view {src} --viewer serve   (or spawn, with a display)")
        return 0
    return from_trace.open_recording(rrd, args.viewer, serve_for_s=args.serve_for, say=say)
