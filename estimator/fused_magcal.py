"""Online hard-iron calibration of the magnetometer for the fused estimator.

While GPS holds the heading, the body-frame field is modelled as the local field (NED) seen
through the known attitude plus the car's hard iron: m = C_bn(psi, pitch, roll) f_ned + h.
That is linear in the six states (f_ned, h), so a small Kalman filter learns both as the car
turns. A car's iron (tenths of a gauss) otherwise makes the compass err by tens of degrees with
a one-cycle dependence on heading, and fails every field-norm check.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from gyrogate.estimator.fused_kalman import scalar_update
from gyrogate.estimator.fused_params import FusedParams
from gyrogate.floats import finite_or_none


def body_from_ned(psi_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """C_bn for ZYX Euler angles (FRD body, NED world)."""
    y, p, r = (math.radians(v) for v in (psi_deg, pitch_deg, roll_deg))
    cy, sy, cp, sp, cr, sr = (
        math.cos(y),
        math.sin(y),
        math.cos(p),
        math.sin(p),
        math.cos(r),
        math.sin(r),
    )
    return np.array(
        [
            [cp * cy, cp * sy, -sp],
            [sr * sp * cy - cr * sy, sr * sp * sy + cr * cy, sr * cp],
            [cr * sp * cy + sr * sy, cr * sp * sy - sr * cy, cr * cp],
        ]
    )


class MagCalibrator:
    """States: local field north, east, down (gauss), hard iron x, y, z (gauss, body)."""

    def __init__(
        self,
        params: FusedParams,
        declination_deg: float | None,
        field_gauss: float | None,
        dip_deg: float | None,
    ) -> None:
        self.p = params
        self.x = np.zeros(6)
        # The hard iron is the centre of the circle the field draws as the car turns; that
        # needs heading changes only. The horizontal field direction is left free, so a
        # constant heading offset (mounting, declination) rotates the learned field instead of
        # biasing the hard iron. A given field pins the vertical component: level driving cannot
        # separate it from the hard iron's z, and small tilt errors that follow the road grade
        # would otherwise drag it away.
        free = params.magcal_field_sigma0_gauss
        vertical = free
        if field_gauss is not None and dip_deg is not None:
            dec = math.radians(declination_deg or 0.0)
            dip = math.radians(dip_deg)
            self.x[:3] = field_gauss * np.array(
                [math.cos(dip) * math.cos(dec), math.cos(dip) * math.sin(dec), math.sin(dip)]
            )
            vertical = 0.0
        h_sigma = params.magcal_hard_sigma0_gauss
        self.P = np.diag([free**2, free**2, vertical**2] + [h_sigma**2] * 3)
        self._q = np.array([1.0, 1.0, 1.0 if vertical > 0 else 0.0, 1.0, 1.0, 1.0])
        self.t_last = -math.inf
        self.updates = 0
        self.rejected = 0
        self._rows = np.zeros((3, 6))
        self._rows[:, 3:] = np.eye(3)

    @property
    def hard_iron_gauss(self) -> np.ndarray:
        return self.x[3:]

    def correct(self, m: np.ndarray) -> np.ndarray:
        return m - self.x[3:]

    def predict(self, dt_s: float) -> None:
        self.P.flat[::7] += self._q * (self.p.magcal_rw_gauss_rts**2 * dt_s)

    def update(
        self, t_s: float, m: np.ndarray, psi_deg: float, pitch_deg: float, roll_deg: float
    ) -> None:
        """One measured field at a well-known attitude."""
        if t_s - self.t_last < self.p.magcal_period_s:
            return
        dt = t_s - self.t_last if math.isfinite(self.t_last) else 0.0
        self.t_last = t_s
        self.predict(min(dt, 60.0))
        c = body_from_ned(psi_deg, pitch_deg, roll_deg)
        rows = self._rows
        rows[:, :3] = c
        pred = rows @ self.x
        r = self.p.magcal_meas_sigma_gauss**2
        # Gate the whole vector first, so a passing disturbance is not half absorbed.
        innov = m - pred
        s_diag = np.einsum("ij,jk,ik->i", rows, self.P, rows) + r
        if float(np.sum(innov * innov / s_diag)) > self.p.magcal_gate_chi2:
            self.rejected += 1
            return
        for i in range(3):
            scalar_update(self.x, self.P, rows[i], float(m[i] - rows[i] @ self.x), r, math.inf)
        self.updates += 1

    def get_state(self) -> dict[str, Any]:
        return {
            "x": self.x.tolist(),
            "P": self.P.tolist(),
            "t_last": finite_or_none(self.t_last),
            "updates": self.updates,
            "rejected": self.rejected,
        }

    def set_state(self, s: Mapping[str, Any]) -> None:
        self.x = np.array(s["x"], dtype=float)
        self.P = np.array(s["P"], dtype=float)
        self._q[2] = 1.0 if self.P[2, 2] > 0 else 0.0
        self.t_last = -math.inf if s["t_last"] is None else float(s["t_last"])
        self.updates = int(s["updates"])
        self.rejected = int(s["rejected"])
