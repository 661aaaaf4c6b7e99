"""The fused estimator's heading filter.

States H (estimator/fused_state.py): [psi deg (IMU heading, true), bias_z deg/s, z
scale-factor error, compass offset deg (residual iron / declination), mount deg (course minus
IMU heading), GPS latency s, antenna slip lever m]. The car's heading is psi + mount.

Measurements, each one scalar: the GPS course compared with the heading at the course's time
of validity (psi then = psi now - what the gyro turned since; the turn's lag and amount make
the course depend on latency and scale factor), plus the kinematic side slip lever x yaw
rate / speed; the tilt-compensated compass against psi + offset; the mean z gyro at
standstill against the bias. What decides whether a measurement is taken (stale fixes,
reversing, disturbed fields) lives in the estimator; this module holds the model.
"""

from __future__ import annotations

import math

import numpy as np

from gyrogate.estimator.angles import wrap180_scalar as wrap180
from gyrogate.estimator.fused_kalman import predict, scalar_update, within_gate
from gyrogate.estimator.fused_params import FusedParams
from gyrogate.estimator.fused_state import H, KalmanState
from gyrogate.estimator.fused_tilt import ZUPT_GATE_SIGMA


class HeadingFilter:
    """Operates on a KalmanState it is given (the estimator's, part of FusedState).

    decl_known: the declination is given; otherwise the mount is pinned at 0 (no noise), as
    only the difference compass-minus-course is observable and it is learned as the offset.
    """

    def __init__(self, params: FusedParams, ks: KalmanState, decl_known: bool) -> None:
        self.params = params
        self.ks = ks
        self._q_mount = params.mount_rw_deg_rts**2 if decl_known else 0.0
        self._eye = np.eye(H.N)

    @property
    def heading_deg(self) -> float:
        """The car's heading, psi + mount, in [0, 360)."""
        return float((self.ks.x[H.PSI] + self.ks.x[H.MOUNT]) % 360.0)

    def output_var(self) -> float:
        """Variance of psi + mount, deg^2."""
        p = self.ks.p
        return float(p[H.PSI, H.PSI] + p[H.MOUNT, H.MOUNT] + 2.0 * p[H.PSI, H.MOUNT])

    def predict(self, dt_s: float, turned_deg: float, angle_var_deg2: float) -> None:
        """Over dt_s in which the gyro turned turned_deg; angle_var_deg2: the heading noise of
        the gyro and of the turn in that time."""
        prm = self.params
        phi = self._eye.copy()
        phi[H.PSI, H.BIAS_Z] = -dt_s
        phi[H.PSI, H.SCALE_Z] = turned_deg
        q = np.array(
            [
                angle_var_deg2,
                prm.gyro_bias_rw_dps_rts**2 * dt_s,
                prm.gyro_scale_rw_rts**2 * dt_s,
                prm.mag_offset_rw_deg_rts**2 * dt_s,
                self._q_mount * dt_s,
                0.0,
                0.0,
            ]
        )
        self.ks.p = predict(self.ks.p, phi, q)

    def open(self, var_deg2: float) -> None:
        """Add var_deg2 to the heading's variance (a gap, a lasting contradiction)."""
        self.ks.p[H.PSI, H.PSI] += var_deg2

    def wrap(self) -> None:
        x = self.ks.x
        x[H.PSI] %= 360.0
        x[H.MAG_OFFSET] = wrap180(x[H.MAG_OFFSET])
        x[H.MOUNT] = wrap180(x[H.MOUNT])

    def slip_deg(self, rate_dps: float, speed_mps: float) -> float:
        """Kinematic side slip of the antenna ahead of the rear axle: lever x yaw rate / v."""
        return float(self.ks.x[H.LEVER] * rate_dps / speed_mps)

    def course_update(
        self,
        innov_deg: float,
        lag_s: float,
        turned_deg: float,
        rate_dps: float,
        speed_mps: float,
        var_deg2: float,
        dry_run: bool = False,
    ) -> bool:
        """One GPS course (innov_deg against psi + mount + slip at its time of validity,
        which was lag_s ago, the gyro having turned turned_deg since, at rate_dps then):
        whether it is inside the gate, and taken if so. dry_run: only whether it would be,
        changing nothing."""
        prm = self.params
        x = self.ks.x
        h = np.array([1.0, lag_s, -turned_deg, 0.0, 1.0, -rate_dps, rate_dps / speed_mps])
        if dry_run:
            return within_gate(innov_deg, self.predicted_var(h) + var_deg2, prm.cog_gate_sigma)
        ok: bool = scalar_update(x, self.ks.p, h, innov_deg, var_deg2, prm.cog_gate_sigma)[0]
        x[H.LATENCY] = min(max(x[H.LATENCY], 0.0), prm.gps_latency_max_s)
        x[H.LEVER] = min(max(x[H.LEVER], -prm.slip_lever_max_m), prm.slip_lever_max_m)
        return ok

    def compass_row(self, lag_s: float, turned_deg: float) -> np.ndarray:
        """Measurement row of a compass heading of lag_s ago (turned_deg since)."""
        return np.array([1.0, lag_s, -turned_deg, 1.0, 0.0, 0.0, 0.0])

    def predicted_var(self, h: np.ndarray) -> float:
        return float(h @ self.ks.p @ h)

    def compass_update(self, h: np.ndarray, innov_deg: float, var_deg2: float) -> None:
        scalar_update(self.ks.x, self.ks.p, h, innov_deg, var_deg2, math.inf)

    def zupt(self, gz_mean_dps: float, gz_var_dps2: float, n: float) -> None:
        """At standstill the mean z gyro is the bias (gz_var / n: its variance)."""
        innov = float(gz_mean_dps - self.ks.x[H.BIAS_Z])
        r = float(gz_var_dps2) / n + self.params.zupt_sigma_dps**2
        scalar_update(self.ks.x, self.ks.p, self._eye[H.BIAS_Z], innov, r, ZUPT_GATE_SIGMA)
