"""DTC memory with ISO 14229-1 status bits (Annex D), fault detection counters, aging and snapshots.

Each monitor reports once per ECU cycle: ``FAILED``, ``PASSED`` or ``NOT_RUN`` (test not completed). The fault
detection counter (FDC, -128..127) debounces: a failed sample adds ``fdc_fail_step`` (from 0 if the counter was
negative: AUTOSAR Dem's "jump up"), a passed one subtracts ``fdc_pass_step``; at +127 the test has failed, at
-128 it has passed (a step of 127/128 reports at once). So a fault confirms after ceil(127 / fail_step) failed
samples in a row, or fewer failed samples spread out as long as the passes between them do not undo them.
Status bits then follow ISO 14229-1 D.2:

* bit 0 testFailed, bit 1 testFailedThisOperationCycle, bit 2 pendingDTC, bit 3 confirmedDTC,
  bit 4 testNotCompletedSinceLastClear, bit 5 testFailedSinceLastClear,
  bit 6 testNotCompletedThisOperationCycle, bit 7 warningIndicatorRequested (DTCs that light the lamp).
* Confirmation threshold: one failed operation cycle (confirmedDTC on the first testFailed).
* Operation cycle: ECU power-up (process start) or ECUReset hardReset. At its end pendingDTC clears if the test
  completed without failure; a confirmed DTC that passed a whole cycle counts one aging cycle, and after
  ``aging_threshold`` such cycles confirmedDTC (and the warning) clear: the DTC has aged out.
* Snapshot at first failure (testFailed with testFailedSinceLastClear still 0): the description's snapshot DIDs.
* Extended data: occurrence counter (cycles with a failure), aging counter, FDC.

Persistence goes through :class:`ecu.diag.nvm.NvmStore` on events only (a status byte, counter or snapshot
changed), at most once per ``min_interval_s`` (``flush``), and at once on a clear.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from ecu.diag.description import Description
from ecu.diag.nvm import NvmStore

TF, TFTOC, PDTC, CDTC, TNCSLC, TFSLC, TNCTOC, WIR = (1 << i for i in range(8))
STATUS_AFTER_CLEAR = TNCSLC | TNCTOC
AVAILABILITY_MASK = 0xFF

FAILED, PASSED, NOT_RUN = 1, -1, 0
PASS_CLEARS = TF | TNCSLC | TNCTOC  # the bits a PASSED report at FDC -128 clears
_BLOCK = "dtc_memory"


class DtcRecord:
    __slots__ = ("number", "status", "fdc", "occurrence", "aging", "snapshot", "_fail_step", "_pass_step",
                 "_wir", "failed_this_cycle_counted")

    def __init__(self, number: int, fail_step: int, pass_step: int, wir: bool):
        self.number = number
        self.status = STATUS_AFTER_CLEAR
        self.fdc = 0
        self.occurrence = 0
        self.aging = 0
        self.snapshot: dict[int, float] | None = None  # DID -> physical value at first failure
        self._fail_step = fail_step
        self._pass_step = pass_step
        self._wir = wir
        self.failed_this_cycle_counted = False

    def to_json(self) -> dict[str, Any]:
        return {"status": self.status, "fdc": self.fdc, "occurrence": self.occurrence, "aging": self.aging,
                "snapshot": None if self.snapshot is None else {f"{k}": v for k, v in self.snapshot.items()}}

    def load_json(self, d: dict[str, Any]) -> None:
        self.status = int(d["status"]) & 0xFF
        self.fdc = max(-128, min(127, int(d["fdc"])))
        self.occurrence = max(0, min(255, int(d["occurrence"])))
        self.aging = max(0, min(255, int(d["aging"])))
        snap = d.get("snapshot")
        self.snapshot = None if snap is None else {int(k): float(v) for k, v in snap.items()}


class DtcMemory:
    """All DTCs of the description; ``report`` once per cycle per monitor, ``flush`` writes NVM when due."""

    def __init__(self, description: Description, nvm: NvmStore, *, aging_threshold: int = 40,
                 min_interval_s: float = 0.1):
        self.description = description
        self.nvm = nvm
        self.aging_threshold = aging_threshold
        self.min_interval_s = min_interval_s
        self.records = {n: DtcRecord(n, d.fdc_fail_step, d.fdc_pass_step, d.warning_indicator)
                        for n, d in description.dtcs.items()}
        self.by_monitor = {d.monitor: self.records[n] for n, d in description.dtcs.items()}
        self.setting_enabled = True  # ControlDTCSetting
        self.dirty = False
        #: bumped whenever a record's status or FDC changes (the records change through this class only)
        self.generation = 0
        self._passed_at = -1  # generation at which passed_is_noop last found ``_passed_records`` all passed
        self._passed_records: Iterable[DtcRecord] | None = None
        self._last_write_s = -1e9
        self.load_error = ""
        self.operation_cycles = 0
        stored = nvm.read(_BLOCK)
        if stored is None and _BLOCK in nvm.errors:
            self.load_error = nvm.errors[_BLOCK]
        if stored is not None:
            for key, d in stored.get("dtcs", {}).items():
                rec = self.records.get(int(key))
                if rec is not None:
                    try:
                        rec.load_json(d)
                    except (KeyError, TypeError, ValueError):
                        self.load_error = f"DTC {key}: bad record"
            self.operation_cycles = int(stored.get("operation_cycles", 0))
        # Power-up: the previous operation cycle ended (cleanly or by kill -9); a new one starts.
        self.new_operation_cycle()

    # ---------------------------------------------------------------- monitors
    def report(self, monitor: str, result: int, snapshot_fn: Callable[[], dict[int, float]] | None = None) -> None:
        """One test result of ``monitor`` (FAILED / PASSED / NOT_RUN) in this cycle."""
        if not self.setting_enabled or result == NOT_RUN:
            return
        rec = self.by_monitor[monitor]
        st = rec.status
        if result != FAILED and rec.fdc == -128 and not st & PASS_CLEARS:
            return  # a PASSED on a passed record changes nothing (the else branch below would leave it as it is)
        if result == FAILED:
            fdc = (rec.fdc if rec.fdc > 0 else 0) + rec._fail_step  # jump up from a passed state
            if fdc >= 127:
                fdc = 127
                if not st & TF or not st & TFTOC:
                    if not st & TFSLC and snapshot_fn is not None:
                        rec.snapshot = snapshot_fn()
                    if not st & TFTOC:
                        rec.occurrence = min(255, rec.occurrence + 1)
                    rec.aging = 0
                    st |= TF | TFTOC | PDTC | CDTC | TFSLC
                    if rec._wir:
                        st |= WIR
                st &= ~(TNCSLC | TNCTOC)  # the test completed (debounced to a result)
        else:
            fdc = -128 if rec._pass_step >= 128 else rec.fdc - rec._pass_step
            if fdc <= -128:
                fdc = -128
                st &= ~(TF | TNCSLC | TNCTOC)
        if fdc != rec.fdc:
            rec.fdc = fdc
            self.generation += 1
        if st != rec.status:
            rec.status = st
            self.dirty = True
            self.generation += 1

    def passed_is_noop(self, records: Iterable[DtcRecord]) -> bool:
        """True if a PASSED ``report`` would change none of ``records`` (each has passed: FDC at -128, and
        neither testFailed nor a testNotCompleted bit is set), or if DTC setting is off (reports are ignored)."""
        if not self.setting_enabled:
            return True
        if records is self._passed_records and self._passed_at == self.generation:
            return True  # no record changed since they were all found passed
        for rec in records:
            if rec.fdc != -128 or rec.status & PASS_CLEARS:
                return False
        self._passed_records, self._passed_at = records, self.generation
        return True

    # ---------------------------------------------------------------- operation cycle
    def new_operation_cycle(self) -> None:
        """End the cycle that ran (pending / aging) and start a new one."""
        for rec in self.records.values():
            st = rec.status
            completed = not st & TNCTOC
            if completed and not st & TFTOC:
                st &= ~PDTC
                if st & CDTC:
                    rec.aging = min(255, rec.aging + 1)
                    if rec.aging >= self.aging_threshold:
                        st &= ~(CDTC | WIR)
            st = (st & ~(TFTOC | TF)) | TNCTOC
            rec.status = st
            rec.fdc = 0
        self.generation += 1
        self.operation_cycles += 1
        self.dirty = True
        self.flush(now_s=None)

    # ---------------------------------------------------------------- services
    def clear(self, group: int) -> bool:
        """ClearDiagnosticInformation: 0xFFFFFF = all, else one DTC; False if the group is unknown."""
        targets = list(self.records.values()) if group == 0xFFFFFF else (
            [self.records[group]] if group in self.records else None)
        if targets is None:
            return False
        for rec in targets:
            rec.status = STATUS_AFTER_CLEAR
            rec.fdc = rec.occurrence = rec.aging = 0
            rec.snapshot = None
        self.generation += 1
        self.dirty = True
        self.flush(now_s=None)
        return True

    def matching(self, mask: int) -> list[DtcRecord]:
        return [r for r in self.records.values() if r.status & mask & AVAILABILITY_MASK]

    # ---------------------------------------------------------------- NVM
    def flush(self, now_s: float | None) -> bool:
        """Write the memory if it changed and (with ``now_s``) the minimum interval has passed."""
        if not self.dirty:
            return False
        if now_s is not None and now_s - self._last_write_s < self.min_interval_s:
            return False
        self.nvm.write(_BLOCK, {"operation_cycles": self.operation_cycles,
                                "dtcs": {str(n): r.to_json() for n, r in self.records.items()}})
        self.dirty = False
        if now_s is not None:
            self._last_write_s = now_s
        return True
