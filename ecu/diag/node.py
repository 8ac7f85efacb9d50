"""The ECU's diagnostic node: ISO-TP link + UDS server + DTC monitors + calibration, hooked into the ECU cycle.

The ECU application (``ecu.app`` or ``ecu.app4w``: a ``DiagnosedEcu``) calls three things, all bounded and
non-blocking:

* ``on_frame(msg)`` for frames with an ID in ``rx_ids`` (queued only);
* ``begin_cycle(app)`` before the controller runs: queued jobs (a calibration write is applied here, between
  two cycles; a DTC clear; an ECUReset) and the actuator-test ramp;
* ``end_cycle(app, out, lateness_ns)`` after the cycle's frames are built: the DTC monitors, one UDS request at
  most, the ISO-TP frames due into ``out``, and the DTC memory's NVM write when one is due (events only).

The node also carries the ECU's XCP-on-CAN slave (``ecu.xcp.slave.XcpSlave``, on unless ``[xcp] enabled =
false``): its CMD frames come through ``on_frame``, its calibration jobs run in ``begin_cycle`` and its command,
response and DAQ packets in ``end_cycle``; XCP calibration goes through this node's calibration store and NVM.

The node owns a clock (``time.monotonic`` in the ECU process, simulated time in tests) for S3, the security
delay and the ramp; the application itself stays clock-free.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import can

from ecu.comms.codec import RejectReason
from ecu.config import ControllerConfig
from ecu.core.controller import EcuMode
from ecu.diag import dtc as dtcmod
from ecu.diag.calibration import CalibrationStore
from ecu.diag.config import DiagConfig
from ecu.diag.description import Description, load_description
from ecu.diag.diagnosed_ecu import DiagnosedEcu
from ecu.diag.dtc import DtcMemory
from ecu.diag.nvm import NvmStore
from ecu.diag.server import DEFAULT_SESSION, DidUnavailable, UdsServer
from ecu.diag.transport import EcuIsoTpLink
from ecu.xcp.config import XcpConfig
from ecu.xcp.slave import XcpSlave

RAMP_NEVER, RAMP_RUNNING, RAMP_COMPLETED, RAMP_STOPPED, RAMP_ABORTED = range(5)
_R = RejectReason
# the reasons the monitors read, as plain ints: an IntEnum member's class attribute costs ~0.15 us a read, and the
# monitors read each several times a cycle
_CRC, _REP, _SKIP, _OOR, _NF = (int(r) for r in (_R.BAD_CRC, _R.COUNTER_REPEATED, _R.COUNTER_SKIPPED,
                                                   _R.OUT_OF_RANGE, _R.NON_FINITE))
#: live DIDs of the four-channel ECU only (``wheel_values`` of ecu.app4w); other ECUs do not support them
WHEEL_DIDS = frozenset({"wheel_speeds", "wheel_slip", "wheel_mu_hat", "wheel_pressure_cmd", "reference_speed"})


#: the monitors _monitors reports every cycle
_MONITORS = ("sensor_timeout", "sensor_implausible", "e2e_crc", "e2e_counter", "loop_overrun")


class DiagNode:
    def __init__(self, *, nvm: NvmStore, secret: bytes, config: DiagConfig | None = None,
                 description: Description | None = None, clock: Callable[[], float] = time.monotonic,
                 xcp: XcpConfig | None = None, can_fd: bool = False):
        self.d = description or load_description()
        self.cfg = config or DiagConfig()
        self.clock = clock
        self.nvm = nvm
        # can_fd: the bus is CAN FD ([can] fd): the physical ISO-TP link on the DBC's FD frames
        self.link = EcuIsoTpLink(self.d, tx_stmin_s=self.cfg.isotp_tx_stmin_s, fd=can_fd)
        xcp_cfg = xcp or XcpConfig()
        self.xcp = XcpSlave(self.d, secret, config=xcp_cfg, max_attempts=self.cfg.security_max_attempts,
                            delay_s=self.cfg.security_delay_s, clock=clock, fd=can_fd) if xcp_cfg.enabled else None
        self._xcp_ids = self.xcp.rx_ids if self.xcp is not None else frozenset()
        self.rx_ids = self.link.rx_ids | self._xcp_ids
        #: the frames this node receives, by DBC name (the ECU process's bus filter)
        self.rx_frames = (self.link.request_frame, self.d.functional_request) + (
            (self.xcp.cmd_frame,) if self.xcp is not None else ())
        self.dtc = DtcMemory(self.d, nvm, aging_threshold=self.cfg.aging_threshold_cycles,
                             min_interval_s=self.cfg.nvm_min_interval_s)
        self._monitored = tuple(self.dtc.by_monitor[m] for m in _MONITORS if m in self.dtc.by_monitor)
        #: the records of _MONITORS in that order (their objects never change: the DTC memory updates them in place)
        self._monitor_records = tuple(self.dtc.by_monitor[m] for m in _MONITORS)
        self.calibration = CalibrationStore(self.d, nvm)
        self.server = UdsServer(self.d, self.cfg, self.dtc, nvm, secret, self, now_s=clock())
        ident = nvm.read("identity")
        if not ident or "serial" not in ident:
            ident = {"serial": os.urandom(6).hex().upper()}
            nvm.write("identity", ident)
        self._serial = str(ident["serial"])
        self._app: DiagnosedEcu | None = None
        self._dtc_states: Callable[[], tuple[tuple[str, bool], ...]] | None = None
        self._prev_states: tuple[tuple[str, bool], ...] | None = None
        self._wheel_values: Callable[[str], Any] | None = None
        self.actuator_torque_nm: float | None = None  # set while the actuator test runs
        self._ramp_state = RAMP_NEVER
        self._ramp_t0 = self._ramp_s = self._ramp_peak = 0.0
        self._ramp_elapsed = 0.0
        self._ramp_last_nm = 0.0
        self._lateness_max_ns = 0
        self._prev_accepted = self._prev_invalid = self._prev_overruns = 0
        self._prev_rc = [0] * (max(_R) + 1)
        self._prev_rejected = 0  # receiver.rejected when _prev_rc was last brought up to date
        self.resets = 0
        self.handled = 0
        self._handler = self._handle  # bound once: end_cycle hands it to the link every cycle

    @property
    def app(self) -> DiagnosedEcu:
        """The application this node is attached to (:meth:`attach`)."""
        if self._app is None:
            raise RuntimeError("DiagNode: not attached to an ECU application yet (attach(app) first)")
        return self._app

    # ------------------------------------------------------------------ attach
    def attach(self, app: DiagnosedEcu) -> ControllerConfig:
        """Bind to the application and apply the calibration stored in NVM; returns the config in use."""
        self._app = app
        # (name, failed) of monitors of the application's own (ecu.app4w: per wheel-speed sensor, inertial sensor)
        self._dtc_states = getattr(app, "dtc_states", None)
        self._wheel_values = getattr(app, "wheel_values", None)
        cfg = self.calibration.apply_stored(app.config)
        if cfg is not app.config:
            app.reconfigure(cfg)
        self.dtc.report("calibration", dtcmod.FAILED if self.calibration.load_error else dtcmod.PASSED,
                        self.snapshot_values)
        self.dtc.flush(now_s=None)
        if self.xcp is not None:
            self.xcp.attach(app, self)
        return cfg

    # ------------------------------------------------------------------ hooks from the ECU cycle
    def on_frame(self, msg: can.Message) -> None:
        if self.xcp is not None and msg.arbitration_id in self._xcp_ids:
            self.xcp.on_frame(msg)
            return
        self.link.on_frame(msg)

    def idle(self) -> bool:
        """Nothing to do until a frame arrives: no job pending, no actuator ramp, no ISO-TP transfer in flight
        (a lockstep ECU then blocks on the bus instead of waking every ms for ``diag_service``)."""
        return (not self.server.busy and self._ramp_state != RAMP_RUNNING and self.link.idle
                and (self.xcp is None or self.xcp.idle))

    def begin_cycle(self, app: DiagnosedEcu) -> None:
        server = self.server
        if server.busy:
            for resp in server.run_jobs(self.clock()):
                self.link.send(resp)
        if self._ramp_state == RAMP_RUNNING:
            self._ramp_step()
        if self.xcp is not None:
            self.xcp.begin_cycle()

    def end_cycle(self, app: DiagnosedEcu, out: list[can.Message], lateness_ns: int = 0) -> None:
        if lateness_ns > self._lateness_max_ns:
            self._lateness_max_ns = lateness_ns
        self._monitors(app)
        server = self.server
        now = -1.0  # the clock is read only for work that needs it (the common cycle has none)
        if server.session != DEFAULT_SESSION:  # tick() (S3) has nothing to do in the default session
            now = self.clock()
            server.tick(now)
        self.handled += self.link.service(out, self._handler)
        dtc = self.dtc
        if dtc.dirty:  # flush() writes nothing otherwise
            dtc.flush(self.clock() if now < 0.0 else now)
        if self.xcp is not None:
            self.xcp.end_cycle(app, out, lateness_ns)

    def _handle(self, payload: bytes, functional: bool) -> bytes | None:
        return self.server.handle(payload, functional, self.clock())

    # ------------------------------------------------------------------ monitors
    def _monitors(self, app: DiagnosedEcu) -> None:
        states = self._dtc_states
        if states is not None:  # the four-channel ECU's per-sensor monitors, reported when their result changes
            now_states = states()
            if now_states is not self._prev_states and now_states != self._prev_states:
                for name, failed in now_states:
                    self.dtc.report(name, dtcmod.FAILED if failed else dtcmod.PASSED, self.snapshot_values)
                self._prev_states = now_states
        receiver = app.receiver
        rc = receiver.reject_counts
        prev = self._prev_rc
        accepted = receiver.accepted
        rejected = receiver.rejected
        invalid = app.sensor_invalid
        # The common cycle: nothing failed, and every monitored DTC has passed already, so that each report
        # below would be a PASSED that changes nothing (dtc.DtcMemory.passed_is_noop): skip them. The counts
        # only grow and ``rejected`` is their sum, so an unchanged total means unchanged monitored counts.
        if (invalid == self._prev_invalid and app.overruns == self._prev_overruns and not app.supervisor.failsafe
                and (rejected == self._prev_rejected or (
                    rc[_CRC] == prev[_CRC] and rc[_REP] == prev[_REP] and rc[_SKIP] == prev[_SKIP]
                    and rc[_OOR] == prev[_OOR] and rc[_NF] == prev[_NF]))
                and self.dtc.passed_is_noop(self._monitored)):
            self._prev_accepted = accepted
            self._prev_rejected = rejected
            return
        # Otherwise (a monitor failed, or one recovers: the cycles after an overrun or a rejected frame while its
        # DTC debounces back), each monitor reports; a PASSED on a record that has passed changes nothing and is
        # skipped here (dtc.DtcMemory.report returns at once for it too), so that one recovering monitor costs one
        # report a cycle, not five.
        valid = (accepted - self._prev_accepted) - (invalid - self._prev_invalid) > 0
        sup = app.supervisor
        report = self.dtc.report
        snap = self.snapshot_values
        pass_clears = dtcmod.PASS_CLEARS
        t_rec, i_rec, c_rec, n_rec, o_rec = self._monitor_records
        if states is None:  # the four-channel ECU: its frames' and sensors' own DTCs (above) name what went silent
            if sup.failsafe:
                report("sensor_timeout", dtcmod.FAILED, snap)
            elif sup.started and valid and (t_rec.fdc != -128 or t_rec.status & pass_clears):
                report("sensor_timeout", dtcmod.PASSED)
        bad = invalid != self._prev_invalid or rc[_OOR] != prev[_OOR] or rc[_NF] != prev[_NF]
        if bad:
            report("sensor_implausible", dtcmod.FAILED, snap)
        elif valid and (i_rec.fdc != -128 or i_rec.status & pass_clears):
            report("sensor_implausible", dtcmod.PASSED)
        if rc[_CRC] != prev[_CRC]:
            report("e2e_crc", dtcmod.FAILED, snap)
        elif valid and (c_rec.fdc != -128 or c_rec.status & pass_clears):
            report("e2e_crc", dtcmod.PASSED)
        if rc[_REP] != prev[_REP] or rc[_SKIP] != prev[_SKIP]:
            report("e2e_counter", dtcmod.FAILED, snap)
        elif valid and (n_rec.fdc != -128 or n_rec.status & pass_clears):
            report("e2e_counter", dtcmod.PASSED)
        overruns = app.overruns
        if overruns != self._prev_overruns:
            report("loop_overrun", dtcmod.FAILED, snap)
        elif o_rec.fdc != -128 or o_rec.status & pass_clears:
            report("loop_overrun", dtcmod.PASSED, snap)
        self._prev_overruns = overruns
        self._prev_accepted = accepted
        self._prev_invalid = invalid
        prev[_CRC], prev[_REP], prev[_SKIP], prev[_OOR], prev[_NF] = rc[_CRC], rc[_REP], rc[_SKIP], rc[_OOR], rc[_NF]
        self._prev_rejected = rejected

    # ------------------------------------------------------------------ EcuPort (what the server asks)
    def snapshot_values(self) -> dict[int, float]:
        names = {d.id: d.name for d in self.d.dids.values()}
        return {did: float(self.live_value(names[did])) for did in self.d.snapshot_dids}

    def live_value(self, name: str) -> Any:  # a number, or a mapping for the multi-field DIDs
        app = self.app
        ctrl = app.ctrl
        if name == "slip":
            return ctrl.slip
        if name == "mu_hat":
            return ctrl.mu_hat
        if name == "active_model":
            return ctrl.active_model
        if name == "ecu_mode":
            return int(app.mode)
        if name == "vehicle_speed":
            return app.vehicle_speed_mps
        if name == "loop_timing":
            late, self._lateness_max_ns = self._lateness_max_ns, 0
            return {"lateness_max_us": late / 1e3, "overruns": app.overruns}
        if name == "reject_counts":
            rc = app.receiver.reject_counts
            return {n: min(rc[r], 0xFFFF) for n, r in zip(
                ("unknown_id", "bad_dlc", "bad_crc", "counter_repeated", "counter_skipped", "out_of_range",
                 "non_finite", "decode_error"), RejectReason)}
        if name in WHEEL_DIDS:
            if self._wheel_values is None:
                raise DidUnavailable(name)
            return self._wheel_values(name)
        raise KeyError(f"live DID {name!r}: no source in ecu.diag.node")

    def identification(self, name: str, default: str) -> str:
        return self._serial if default == "@installation" else default

    def at_standstill(self) -> bool:
        app = self.app
        sup = app.supervisor
        return sup.started and not sup.failsafe and app.vehicle_speed_mps < self.cfg.standstill_speed_mps

    def abs_active(self) -> bool:
        return self.app.mode == EcuMode.ACTIVE

    def current_config(self) -> ControllerConfig:
        return self.app.config

    def apply_config(self, config: ControllerConfig, field: str, value: float) -> None:
        self.app.reconfigure(config)
        self.commit_calibration(field, value)

    def apply_working(self, config: ControllerConfig) -> None:
        """Run on ``config`` from the next cycle on without persisting it (an XCP working-page write)."""
        self.app.reconfigure(config)

    def commit_calibration(self, field: str, value: float) -> None:
        """Persist one calibration value (the NVM block of ecu.diag.calibration): a UDS write, an XCP page copy."""
        self.calibration.commit(field, value, self.app.cycle_count)
        self.dtc.report("calibration", dtcmod.PASSED)

    def ecu_reset(self, kind: int) -> None:
        self.resets += 1
        self.ramp_stop()
        reset = getattr(self.app, "reset_controller", None)  # the four-channel ECU resets all of its channels
        if reset is not None:
            reset()
        else:
            self.app.ctrl.reset()
        if kind == 0x01:  # hardReset: a new operation cycle, as a power cycle
            self.dtc.new_operation_cycle()
        if self.xcp is not None:  # RAM re-initialised: the XCP working page is the reference page again
            self.xcp.on_reset()

    def ramp_start(self, peak_nm: float, ramp_s: float) -> None:
        self._ramp_state = RAMP_RUNNING
        self._ramp_t0 = self.clock()
        self._ramp_s = ramp_s
        self._ramp_peak = peak_nm
        self._ramp_elapsed = 0.0
        self._ramp_step()

    def ramp_stop(self) -> None:
        if self._ramp_state == RAMP_RUNNING:
            self._ramp_state = RAMP_STOPPED
        self.actuator_torque_nm = None

    def ramp_state(self) -> tuple[int, float, float]:
        return self._ramp_state, self._ramp_elapsed, self._ramp_last_nm

    def _ramp_step(self) -> None:
        t = self.clock() - self._ramp_t0
        self._ramp_elapsed = t
        if not self.at_standstill():
            self._ramp_state = RAMP_ABORTED
            self.actuator_torque_nm = None
            return
        if t >= self._ramp_s:
            self._ramp_state = RAMP_COMPLETED
            self.actuator_torque_nm = None
            return
        half = self._ramp_s / 2
        torque = self._ramp_peak * (t / half if t < half else (self._ramp_s - t) / half)
        self._ramp_last_nm = torque
        self.actuator_torque_nm = torque

    # ------------------------------------------------------------------ reporting
    def report(self) -> dict[str, Any]:
        """For ecu_report.json: DTCs with status, calibration values and writes, counters."""
        return {"dtcs": {f"0x{n:06X}": {"name": self.d.dtcs[n].name, "status": f"0x{r.status:02X}",
                                        "occurrence": r.occurrence, "snapshot": r.snapshot}
                         for n, r in self.dtc.records.items()},
                "calibration": dict(self.calibration.values), "calibration_writes": list(self.calibration.writes),
                "requests": self.server.requests, "nrc_counts": {f"0x{k:02X}": v for k, v in self.server.nrc_counts.items()},
                "isotp_errors": self.link.errors, "resets": self.resets, "nvm_writes": self.nvm.writes,
                "xcp": None if self.xcp is None else {"commands": self.xcp.commands, "errors": {
                    f"0x{k:02X}": v for k, v in self.xcp.errors.items()}, "rejected": self.xcp.rejected,
                    "dtos": self.xcp.daq.dtos_sent if self.xcp.daq is not None else 0},
                "nvm_write_errors": dict(self.nvm.write_errors)}
