"""The ECU's own measurement of each cycle (what an XCP DAQ list would give), preallocated, dumped after a run."""

from __future__ import annotations

from array import array

import numpy as np

from ecu.core.controller import AbsController


def ecu_columns(n_models: int) -> list[str]:
    """Columns the ECU records per cycle; names shared with trace.csv."""
    return (["time_s", "slip_ecu", "mu_hat", "theta_ls", "V_adaptive"]
            + [f"V_model_{i}" for i in range(1, n_models + 1)]
            + ["active_model", "torque_cmd_nm", "u_a_nm", "u_s_nm", "ecu_mode_internal"]
            + EXTRA_COLUMNS)


# What the switch saw: the controller's slip target, the surface (shape) in force, whether (42) was allowed to act
# (trusted data), the LS misfit and bias bound of that shape, and the modelled applied torque.
EXTRA_COLUMNS = ["slip_target", "surface", "ls_trusted", "ls_spread", "ls_bias", "torque_est_nm"]


class EcuTrace:
    """Per-cycle controller state in preallocated float64 arrays (``capacity`` cycles at most)."""

    def __init__(self, n_models: int, capacity: int):
        self.names = ecu_columns(n_models)
        self.capacity = capacity
        self._cols = [array("d", bytes(8 * capacity)) for _ in self.names]
        self._v = self._cols[4:5 + n_models]
        self._n_v = n_models + 1
        self.n = 0
        self.switch_events: list[dict] = []
        self._last_model = 0

    def record(self, time_s: float, ctrl: AbsController) -> None:
        """Append one cycle (no-op once full, so a long run never grows memory in the loop)."""
        k = self.n
        if k >= self.capacity:
            return
        c = self._cols
        c[0][k] = time_s
        c[1][k] = ctrl.slip
        c[2][k] = ctrl.mu_hat
        c[3][k] = ctrl.theta_ls
        ve = ctrl.v_est
        for i in range(self._n_v):
            self._v[i][k] = ve[i]
        j = 5 + self._n_v - 1
        c[j][k] = ctrl.active_model
        c[j + 1][k] = ctrl.torque_cmd_nm
        c[j + 2][k] = ctrl.u_a
        c[j + 3][k] = ctrl.u_s
        c[j + 4][k] = float(ctrl.mode)
        c[j + 5][k] = ctrl.slip_target
        c[j + 6][k] = ctrl.shape
        c[j + 7][k] = 1.0 if ctrl.ls_trusted else 0.0
        c[j + 8][k] = ctrl.ls_spread
        c[j + 9][k] = ctrl.ls_bias
        c[j + 10][k] = ctrl.torque_est_nm
        if ctrl.switched_to:
            self.switch_events.append({"time_s": time_s, "from": self._last_model, "to": ctrl.switched_to,
                                       "delta_v": ctrl.switch_delta_v})
            self._last_model = ctrl.switched_to
        self.n = k + 1

    def columns(self) -> dict[str, np.ndarray]:
        """The recorded cycles as numpy arrays by column name."""
        return {n: np.frombuffer(c, dtype=np.float64, count=self.n).copy() for n, c in zip(self.names, self._cols)}


def write_columns_csv(path, columns: dict[str, np.ndarray]) -> None:
    """Write columns as CSV with a header (full float precision)."""
    import csv

    names = list(columns)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        w.writerows(zip(*(columns[n].tolist() for n in names)))
