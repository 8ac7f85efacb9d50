"""HIL test automation: a rig for tests, signal-level checks on DBC names, monitors, the DBC interaction layer,
log replay, and the pytest plugin (``plant_hil.testing.plugin``, registered under ``pytest11``).

    from plant_hil.testing import sig, EcuMode

    def test_activation(abs_rig):
        rig = abs_rig("paper")
        rig.wait_for(sig("BrakeCmd.AbsActive") == 1, within_s=0.05)

The names below are imported when first used (PEP 562): the rig's child processes (``python -m
plant_hil.testing.rt_tap``, ``rt_probe``, ``rt_plant``, ``ecu_build_main``) import this package before their own
module, and each of them would otherwise pay for the whole rig and python-can's MF4 classes (~0.7 s a start).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the names for type checkers and editors; at run time __getattr__ below
    from ecu.comms.codec import EcuMode, FaultFlag  # noqa: F401
    from plant_hil.testing.bus_host import BusHost, default_bus  # noqa: F401
    from plant_hil.testing.interaction import InteractionLayer, PeriodicFrame  # noqa: F401
    from plant_hil.testing.monitors import CycleTimeMonitor, E2EMonitor  # noqa: F401
    from plant_hil.testing.rig import Hit, Rig, RigConfig, RigError  # noqa: F401
    from plant_hil.testing.signals import Condition, Sample, SignalError, sig  # noqa: F401

#: exported name -> the module that defines it
_EXPORTS = {
    "EcuMode": "ecu.comms.codec", "FaultFlag": "ecu.comms.codec",
    "BusHost": "plant_hil.testing.bus_host", "default_bus": "plant_hil.testing.bus_host",
    "InteractionLayer": "plant_hil.testing.interaction", "PeriodicFrame": "plant_hil.testing.interaction",
    "CycleTimeMonitor": "plant_hil.testing.monitors", "E2EMonitor": "plant_hil.testing.monitors",
    "Hit": "plant_hil.testing.rig", "Rig": "plant_hil.testing.rig", "RigConfig": "plant_hil.testing.rig",
    "RigError": "plant_hil.testing.rig",
    "Condition": "plant_hil.testing.signals", "Sample": "plant_hil.testing.signals",
    "SignalError": "plant_hil.testing.signals", "sig": "plant_hil.testing.signals",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next lookup finds it without this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
