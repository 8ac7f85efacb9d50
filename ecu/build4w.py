"""The four-channel ECU built from its configuration file: the one way every caller builds it.

The file is a scenario (or the rig's ECU calibration) holding ``[controller]``, ``[safety]``, ``[run]``, the
four-channel ECU's ``[abs]`` table and the bus's ``[can]`` (``fd``: the DBC's CAN FD frame, ``ecu.comms.can_fd``). The ECU process (``abs-ecu --vehicle four_wheel``), the in-process lockstep
run, the pytest plugin's rig and the jitter command's hot cycle all pass only that file (and, for the rig, the
test's build of the application class); what the tables mean and how they are checked is decided here.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from ecu.app4w import FourWheelEcuApplication
from ecu.comms.can_fd import CanConfig
from ecu.config import ControllerConfig
from ecu.config4w import FourChannelConfig, load_four_channel_config
from ecu.process_files import load_configs
from ecu.safety import SafetyConfig
from ecu.typed_config import ConfigError, from_mapping, load_toml


@dataclass(frozen=True)
class FourWheelEcuConfig:
    """The four-channel ECU's configuration: the per-wheel core's controller, the receive checks, the ``[abs]``
    calibration (its ``period_s`` equal to the controller's)."""

    controller: ControllerConfig
    safety: SafetyConfig
    four: FourChannelConfig
    can: CanConfig = CanConfig()


def load_four_wheel_ecu_config(path: str | os.PathLike[str] | None) -> FourWheelEcuConfig:
    """The four-channel ECU's configuration from ``path`` (None: the defaults); ConfigError names the file, the
    table and the field."""
    p = Path(path) if path is not None else None
    controller, safety = load_configs(p)
    table = load_toml(p).get("abs", {}) if p is not None else {}
    source = f"{path} [abs]"
    if not isinstance(table, Mapping):
        raise ConfigError(str(path), "abs", "a table", table)
    four = load_four_channel_config(table, source=source)
    if abs(four.period_s - controller.period_s) > 1e-15:
        raise ConfigError(source, "period_s", f"equal to the control period ({controller.period_s} s)",
                          four.period_s)
    data = load_toml(p) if p is not None else {}
    can = from_mapping(CanConfig, data.get("can", {}), source=f"{path} [can]")
    return FourWheelEcuConfig(controller, safety, four, can)


def build_four_wheel_ecu(config: FourWheelEcuConfig, controller: str, *, trace_capacity: int = 0,
                         build: type[FourWheelEcuApplication] = FourWheelEcuApplication) -> FourWheelEcuApplication:
    """The four-channel ECU application of ``config`` with the ``controller`` kind ("acs" or "acm") in every
    wheel's core; ``trace_capacity`` periods of trace (0: none); ``build``: the application class (a test's
    build derives from FourWheelEcuApplication)."""
    return build(config.controller, controller, config.safety, config.four, trace_capacity=trace_capacity,
                 can_fd=config.can.fd)


def four_wheel_ecu(path: str | os.PathLike[str] | None, controller: str, *, trace_capacity: int = 0,
                   build: type[FourWheelEcuApplication] = FourWheelEcuApplication) -> FourWheelEcuApplication:
    """``build_four_wheel_ecu`` of the configuration in ``path``."""
    return build_four_wheel_ecu(load_four_wheel_ecu_config(path), controller, trace_capacity=trace_capacity,
                                build=build)
