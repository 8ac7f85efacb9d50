"""Electronic brake-force distribution of the four-channel ABS (``ecu.core.four_channel``, step 7 of its
module docstring): while no rear wheel is in ABS, the rear pressure is limited by the rear/front slip difference.
Pure: numbers in, numbers out."""

from __future__ import annotations


class RearEbd:
    """The EBD step of :class:`ecu.core.four_channel.PyFourChannelAbs` (its state is that object's)."""

    _wheel_ok: list[bool]
    slip: list[float]
    ebd_active: bool
    _ebd_limit: float
    _ebd_on: float
    _ebd_diff_dump: float
    _ebd_dump: float
    _ebd_rise: float

    def _ebd(self, out: list[float], pedal: float) -> None:
        """Rear pressure limited by the rear/front slip difference (module docstring, step 7)."""
        ok = self._wheel_ok
        n_f = 0
        s_f = 0.0
        for i in range(2):
            if ok[i]:
                s_f += self.slip[i]
                n_f += 1
        s_r = -1.0
        for i in (2, 3):
            if ok[i] and self.slip[i] > s_r:
                s_r = self.slip[i]
        if n_f == 0 or s_r < -0.5:
            self.ebd_active = False
            return
        diff = s_r - s_f / n_f
        if not self.ebd_active:
            if diff < self._ebd_on:
                return
            self.ebd_active = True
            self._ebd_limit = out[2] if out[2] < out[3] else out[3]
        if diff >= self._ebd_diff_dump:
            self._ebd_limit -= self._ebd_dump
            if self._ebd_limit < 0.0:
                self._ebd_limit = 0.0
        elif diff < self._ebd_on:
            self._ebd_limit += self._ebd_rise
            if self._ebd_limit >= pedal:
                self.ebd_active = False
                return
        lim = self._ebd_limit
        if out[2] > lim:
            out[2] = lim
        if out[3] > lim:
            out[3] = lim
