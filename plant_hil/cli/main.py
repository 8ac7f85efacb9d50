"""`abs-hil`: one subcommand per module in plant_hil.cli (python-can / cantools style)."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from ecu import lean_can  # noqa: F401 - first: python-can without asammdf (its doc: ~0.5 s a start)
from ecu.cli_errors import ENV_DEBUG, run_guarded
from ecu.log import configure_cli_logging

# Every module of this package with a register(subparsers) is a subcommand (cantools' subparsers layout).
FIRST = ("run", "simulate", "compare")  # shown first in --help
# The packaged four-wheel scenario on the paper's road (plant_hil/data/scenarios/paper_4w.toml): the ECU estimates
# the vehicle's speed from its wheels. ``abs-hil run paper`` is the paper's quarter car with its known speed.
DEFAULT_ARGV = ["run", "paper_4w"]


def subcommands() -> list[str]:
    import plant_hil.cli as pkg

    names = [m.name for m in pkgutil.iter_modules(pkg.__path__) if m.name != "main" and not m.name.startswith("_")]
    return sorted(names, key=lambda n: (FIRST.index(n) if n in FIRST else len(FIRST), n))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="abs-hil", description="ABS ECU emulator: HIL rig, offline runs, reports.")
    debug_help = f"on an error, the traceback instead of one line (also {ENV_DEBUG}=1)"
    parser.add_argument("--debug", action="store_true", help=debug_help)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in subcommands():
        module = importlib.import_module(f"plant_hil.cli.{name}")
        if hasattr(module, "register"):
            module.register(sub)
    for p in sub.choices.values():  # `abs-hil run ... --debug` as well as `abs-hil --debug run ...`
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=debug_help)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        argv = list(DEFAULT_ARGV)
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_cli_logging()
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    # every error a user can cause: one line naming the file or option, exit 2 (input) or 1 (environment)
    return run_guarded(f"abs-hil {args.command}", lambda: int(args.func(args) or 0), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
