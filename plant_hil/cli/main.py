"""`abs-hil`: one subcommand per module in plant_hil.cli (python-can / cantools style)."""

from __future__ import annotations

import argparse
import importlib
import sys

from ecu.typed_config import ConfigError

# Subcommand modules, each with register(subparsers); listed so `abs-hil --help` shows them all.
SUBCOMMANDS = ("simulate", "compare", "bench")
DEFAULT_ARGV = ["compare", "scenarios/paper.toml"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="abs-hil", description="ABS ECU emulator: HIL rig, offline runs, reports.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(f"plant_hil.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        argv = list(DEFAULT_ARGV)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"abs-hil: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("abs-hil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
