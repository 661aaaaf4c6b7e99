"""The fused estimator's tilt filter: roll, pitch and the x/y gyro biases.

States T (estimator/fused_state.py): [roll deg, pitch deg, bias_x deg/s, bias_y deg/s].
Predicted by the gyro integration (roll and pitch drift with the biases), updated from the
averaged specific force once the car's own acceleration is taken out (gravity alone then
gives roll and pitch, `gravity_tilt_deg`), and from zero-rate updates at standstill.

It is kept apart from the heading filter because the two share nothing but the gyro
integration: the tilt filter's errors reach the heading only through the compass's tilt
compensation and the gyro's projection, both evaluated at the filter updates.
"""

from __future__ import annotations

import math

import numpy as np

from gyrogate.estimator.angles import wrap180_scalar as wrap180
from gyrogate.estimator.fused_kalman import predict, scalar_update
from gyrogate.estimator.fused_params import FusedParams
from gyrogate.estimator.fused_state import KalmanState, T
from gyrogate.estimator.tilt import gravity_tilt_deg

# A specific force this far below 1 g (free fall, a bad sample) says nothing about gravity.
_MIN_FORCE_G = 0.3
ZUPT_GATE_SIGMA = 8.0


class TiltFilter:
    """Operates on a KalmanState it is given (the estimator's, part of FusedState)."""

    def __init__(self, params: FusedParams, ks: KalmanState) -> None:
        self.params = params
        self.ks = ks
        self._eye = np.eye(T.N)

    @property
    def roll_deg(self) -> float:
        return float(self.ks.x[T.ROLL])

    @property
    def pitch_deg(self) -> float:
        return float(self.ks.x[T.PITCH])

    @property
    def sigma_deg(self) -> float:
        """Root of the summed roll and pitch variances."""
        p = self.ks.p
        return math.sqrt(float(p[T.ROLL, T.ROLL] + p[T.PITCH, T.PITCH]))

    def start(self, a0: np.ndarray) -> None:
        """Roll and pitch from the first sample's specific force, when it is usable."""
        if np.isfinite(a0).all() and np.linalg.norm(a0) > 0.5:
            roll, pitch = gravity_tilt_deg(a0[0], a0[1], a0[2])
            self.ks.x[T.ROLL] = roll
            self.ks.x[T.PITCH] = pitch

    def coefficients(self) -> tuple[float, float, float, float]:
        """sin roll, cos roll, cos pitch, tan pitch: the gyro projection between updates."""
        r = math.radians(self.ks.x[T.ROLL])
        p = math.radians(self.ks.x[T.PITCH])
        return (math.sin(r), math.cos(r), math.cos(p), math.tan(p))

    def predict(self, dt_s: float, angle_var_deg2: float) -> None:
        """Over dt_s, with angle_var_deg2 of noise on roll and pitch (gyro and turn noise)."""
        phi = self._eye.copy()
        phi[T.ROLL, T.BIAS_X] = -dt_s
        phi[T.PITCH, T.BIAS_Y] = -dt_s
        bq = self.params.gyro_bias_rw_dps_rts**2 * dt_s
        q = np.array([angle_var_deg2, angle_var_deg2, bq, bq])
        self.ks.p = predict(self.ks.p, phi, q)

    def open_after_gap(self) -> None:
        s0 = self.params.tilt_sigma0_deg**2
        self.ks.p[T.ROLL, T.ROLL] += s0
        self.ks.p[T.PITCH, T.PITCH] += s0

    def zupt(self, gm: np.ndarray, gvar: np.ndarray, n: float) -> None:
        """At standstill the mean x/y gyro is the bias (gvar / n: its variance)."""
        z2 = self.params.zupt_sigma_dps**2
        for axis, state in ((0, T.BIAS_X), (1, T.BIAS_Y)):
            innov = float(gm[axis] - self.ks.x[state])
            r = float(gvar[axis]) / n + z2
            scalar_update(self.ks.x, self.ks.p, self._eye[state], innov, r, ZUPT_GATE_SIGMA)

    def update(self, f: np.ndarray, car_g: tuple[float, float], car_sigma_deg: float) -> None:
        """One averaged specific force f (g), the car's own horizontal acceleration car_g
        (x, y in g, sensor axes) taken out; car_sigma_deg: the tilt error that removal leaves."""
        prm = self.params
        ax, ay = car_g
        dx, dy, dz = ax - f[0], ay - f[1], -f[2]
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if norm < _MIN_FORCE_G:
            return
        roll_m, pitch_m = gravity_tilt_deg(-dx, -dy, -dz)
        r = prm.tilt_meas_sigma_deg**2 + (prm.tilt_norm_deg_per_g * (norm - 1.0)) ** 2
        r += car_sigma_deg * car_sigma_deg
        x, p = self.ks.x, self.ks.p
        innov = wrap180(roll_m - x[T.ROLL])
        scalar_update(x, p, self._eye[T.ROLL], innov, r, prm.tilt_gate_sigma)
        innov = pitch_m - x[T.PITCH]
        scalar_update(x, p, self._eye[T.PITCH], innov, r, prm.tilt_gate_sigma)
