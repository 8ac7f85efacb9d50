"""``python -m plant_hil.testing.ecu_build_main BUILD [python -m ecu options]``: the ECU process with another
application class (``BUILD``: "module:Class" or "path/to/file.py:Class", an ``ecu.app.EcuApplication``
subclass, or with ``--vehicle four_wheel`` an ``ecu.app4w.FourWheelEcuApplication`` one), so that a changed or
deliberately broken build runs as its own process, in real time, exactly as the shipped one does (same options,
same runtime, same exit codes)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print("ecu_build_main: error: expected BUILD then the options of python -m ecu", file=sys.stderr)
        return 2
    import ecu.__main__ as ecu_main
    from plant_hil.testing.rig_config import RigError, load_ecu_build

    # the ECU's own parser reads --vehicle (a bad option is its error, reported by ecu_main.main below)
    known, _ = ecu_main.build_parser().parse_known_args(argv[1:])
    four_wheel = known.vehicle == "four_wheel"
    try:
        if four_wheel:
            from ecu.app4w import FourWheelEcuApplication

            cls = load_ecu_build(argv[0], FourWheelEcuApplication)
        else:
            cls = load_ecu_build(argv[0])
    except RigError as exc:
        print(f"ecu_build_main: error: {exc}", file=sys.stderr)
        return 2
    if four_wheel:
        ecu_main.FourWheelBuild = cls  # the one name the four-channel ECU's process builds its application from
    else:
        ecu_main.EcuApplication = cls  # type: ignore[misc] - the one name main() builds its application from
    return ecu_main.main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
