"""Diagnostics of the ECU: UDS (ISO 14229) over ISO-TP (ISO 15765-2), DTC memory, calibration, security access.

``description`` (the one source: dbc/abs_diag.toml), ``server`` (UDS services, pure), ``transport`` (can-isotp's
thread-less core), ``dtc`` (status bits, aging, snapshots), ``calibration``, ``security``, ``nvm`` (atomic
blocks), ``node`` (all of it hooked into the ECU cycle).
"""
