"""`abs-hil a2l [SCENARIO] --out FILE`: the A2L of the ECU that `abs-hil run SCENARIO` starts, for an XCP master.

    abs-hil a2l --out abs_ecu_4w.a2l                 # the four-channel ECU of the default scenario (paper_4w)
    abs-hil a2l paper --out abs_ecu.a2l              # the paper's quarter-car ECU

Generated from the ECU itself (ecu.xcp.a2l): the addresses of the memory image its XCP slave serves, the
conversions and limits of the typed configuration and the diagnostic description, IF_DATA XCP with XCP_ON_CAN
(the DBC's identifiers and bit rate; with the scenario's `[can] fd = true` XCP on CAN FD: the FD frames, MAX_CTO /
MAX_DTO 64 and the CAN_FD block). The measurements depend on the ECU kind and its model bank: pass the
scenario (and --controller) the run uses. Exit codes: 0 written, 2 bad input.
"""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("a2l", help="write the ECU's A2L (XCP on CAN measurement and calibration description)")
    p.add_argument("scenario", type=Path, nargs="?", default=Path("paper_4w"),
                   help="scenario TOML file or packaged name, as for `abs-hil run` (default paper_4w)")
    p.add_argument("--controller", choices=("acs", "acm"), default="acm")
    p.add_argument("--out", type=Path, required=True, help="the A2L file to write")
    p.set_defaults(func=run)


def build_ecu(scenario: Path, controller: str):
    """The ECU application `abs-hil run` starts for ``scenario`` (its configuration, its vehicle kind)."""
    from ecu.app import EcuApplication
    from ecu.build4w import four_wheel_ecu
    from ecu.process_files import load_configs
    from plant_hil.vehicle.scenario import resolve_scenario_path
    from plant_hil.vehicle.scenario4w import is_four_wheel_file

    path = resolve_scenario_path(scenario)
    if is_four_wheel_file(path):
        return four_wheel_ecu(path, controller)
    ctrl_cfg, safety = load_configs(path)
    return EcuApplication(ctrl_cfg, controller, safety)


def run(args) -> int:
    from ecu.__main__ import load_can_config
    from ecu.diag.description import load_description
    from ecu.xcp.a2l import a2l_text
    from plant_hil.vehicle.scenario import resolve_scenario_path

    app = build_ecu(args.scenario, args.controller)
    fd = load_can_config(resolve_scenario_path(args.scenario)).fd  # the ECU's [can] fd, as `abs-hil run` gives it
    args.out.write_text(a2l_text(app, load_description(), fd=fd))
    print(f"{args.out}: A2L of the {'four-channel' if hasattr(app, 'abs4') else 'quarter-car'} ECU")
    return 0
