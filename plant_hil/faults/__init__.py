"""Fault injection for the HIL rig: fault files, the injector node, and the runner's scheduled events.

* :mod:`plant_hil.faults.config` -- the fault-file format and its validation (ConfigError -> exit 2);
* :mod:`plant_hil.faults.mutate` -- faulty frames made from genuine ones (pure functions);
* :mod:`plant_hil.faults.injector` -- the injector node (`python -m plant_hil.faults.injector`);
* :mod:`plant_hil.faults.events` -- the scheduled events (kill/restart the ECU, stop the bus server).

This package imports none of them: ``python -m plant_hil.faults.injector`` imports it first, and the injector
imports python-can without its MF4 classes (``ecu.lean_can``) only if nothing did so before.
"""
