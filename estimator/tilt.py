"""Pitch and roll from accelerometer and gyro X/Y: a two-state extended Kalman filter.

State x = [roll phi, pitch theta] (ZYX Euler angles of the FRD body frame, radians inside).

Predict: the Euler-angle kinematics driven by the body rates p, q, r (gyro X, Y, Z), which are
nonlinear in the state (hence the EKF: F is their Jacobian):

    phi'   = p + (q sin phi + r cos phi) tan theta
    theta' = q cos phi - r sin phi

Update: at rest the accelerometer measures the specific force -g in body axes,
f = (sin theta, -sin phi cos theta, -cos phi cos theta) g (level: az = -1). It is converted to
a roll/pitch pseudo-measurement, phi_a = atan2(-ay, -az), theta_a = atan2(ax, hypot(ay, az)),
with unit measurement matrix: the same first-order information as the three-axis model, in a
2x2 update that is cheap in a per-sample loop. The car's own accelerations (braking,
centripetal) are not removed here (that is the fused estimator's job); a sample whose specific
force norm is further than `accel_gate_g` from 1 g (a pothole, a shock) skips the update.

Noise is given as densities so that the filter's behaviour (its time constant, about
accel_noise_g_rthz / gyro_noise_rad_rthz seconds) does not change with the sample rate:
process noise Q = (gyro density)^2 dt per axis, measurement noise R = (accel density)^2 / dt.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

_D2R = math.pi / 180.0
_R2D = 180.0 / math.pi
_MIN_COS_PITCH = 1e-3  # keeps tan/sec finite at the gimbal lock a car never reaches


@dataclass(frozen=True)
class TiltSettings:
    """Noise parameters of the tilt EKF.

    gyro_noise_dps_rthz: process noise density on roll and pitch, deg/s/sqrt(Hz). Covers gyro
        white noise (ADIS16405: 0.05) plus what the model leaves out (bias residuals, scale
        errors). Default 0.1.
    accel_noise_g_rthz: accelerometer measurement noise density, g/sqrt(Hz) (about rad/sqrt(Hz)
        of tilt). Covers sensor noise and, mostly, the vibration and accelerations of a moving
        car. Default 0.05: with the gyro default a tilt time constant of about 29 s, long
        against a turn (a 90 deg junction takes 3-10 s at 0.1-0.25 g of centripetal
        acceleration, which a 3 s filter would take for 5-14 deg of roll and pass on to the
        compass at tan(dip) ~ 1.7 times that) and short against the drift of a calibrated
        gyro (0.01 deg/s x 29 s = 0.3 deg).
    accel_gate_g: skip the accelerometer update when | |f| - 1 g | exceeds this, g. Default 0.3.
    initial_sigma_deg: 1-sigma of the initial roll and pitch (taken from the first accel
        sample), degrees. Default 5.
    """

    gyro_noise_dps_rthz: float = 0.1
    accel_noise_g_rthz: float = 0.05
    accel_gate_g: float = 0.3
    initial_sigma_deg: float = 5.0


def accel_tilt_deg(accel_g: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(roll_deg, pitch_deg) of the gravity direction in each (..., 3) specific-force row
    (the tilt a static accelerometer shows; any unit, only the direction matters)."""
    a = np.asarray(accel_g, dtype=float)
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    roll = np.rad2deg(np.arctan2(-ay, -az))
    pitch = np.rad2deg(np.arctan2(ax, np.hypot(ay, az)))
    return roll, pitch


def gravity_tilt_deg(fx: float, fy: float, fz: float) -> tuple[float, float]:
    """(roll_deg, pitch_deg) of one specific-force vector taken as gravity alone (FRD, level
    and at rest f = (0, 0, -1) g; any unit)."""
    return math.degrees(math.atan2(-fy, -fz)), math.degrees(math.atan2(fx, math.hypot(fy, fz)))


class TiltEkf:
    """Streaming roll/pitch EKF. Call `step` once per IMU sample, in time order.

    Angles in and out are degrees, rates deg/s, specific force g, time steps seconds.
    `roll_rad`, `pitch_rad` (and their sines/cosines) are exposed for callers' per-sample math.
    Before the first `step` with a usable accelerometer sample the filter is uninitialised
    (`initialised` False) and reports zero tilt.
    """

    def __init__(self, settings: TiltSettings | None = None) -> None:
        self.settings = settings or TiltSettings()
        self.initialised = False
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        # Covariance, symmetric 2x2: [[p00, p01], [p01, p11]].
        self._p00 = self._p11 = (self.settings.initial_sigma_deg * _D2R) ** 2
        self._p01 = 0.0
        self._q_rate = (self.settings.gyro_noise_dps_rthz * _D2R) ** 2
        self._r_rate = self.settings.accel_noise_g_rthz**2
        self.updates_skipped = 0

    @property
    def roll_deg(self) -> float:
        return self.roll_rad * _R2D

    @property
    def pitch_deg(self) -> float:
        return self.pitch_rad * _R2D

    @property
    def sigma_deg(self) -> tuple[float, float]:
        """1-sigma of (roll, pitch), degrees."""
        return math.sqrt(self._p00) * _R2D, math.sqrt(self._p11) * _R2D

    def initialise(self, ax_g: float, ay_g: float, az_g: float) -> bool:
        """Set roll and pitch from one accelerometer sample; False if it is unusable."""
        if not (math.isfinite(ax_g) and math.isfinite(ay_g) and math.isfinite(az_g)):
            return False
        if ax_g == 0.0 and ay_g == 0.0 and az_g == 0.0:
            return False
        self.roll_rad = math.atan2(-ay_g, -az_g)
        self.pitch_rad = math.atan2(ax_g, math.hypot(ay_g, az_g))
        s2 = (self.settings.initial_sigma_deg * _D2R) ** 2
        self._p00, self._p01, self._p11 = s2, 0.0, s2
        self.initialised = True
        return True

    def predict(self, p_dps: float, q_dps: float, r_dps: float, dt_s: float) -> None:
        """Propagate over dt_s with body rates (bias already removed; a trapezoid mean of the
        step's two samples is the natural choice)."""
        if dt_s <= 0.0:
            return
        p, q, r = p_dps * _D2R, q_dps * _D2R, r_dps * _D2R
        phi, th = self.roll_rad, self.pitch_rad
        sp, cp = math.sin(phi), math.cos(phi)
        ct = math.cos(th)
        if abs(ct) < _MIN_COS_PITCH:
            ct = math.copysign(_MIN_COS_PITCH, ct)
        tt = math.sin(th) / ct
        a = q * sp + r * cp
        b = q * cp - r * sp
        self.roll_rad = phi + dt_s * (p + a * tt)
        self.pitch_rad = th + dt_s * b
        # F = I + dt * d(f)/d(phi, theta)
        f00 = 1.0 + dt_s * b * tt
        f01 = dt_s * a / (ct * ct)
        f10 = -dt_s * a
        p00, p01, p11 = self._p00, self._p01, self._p11
        # P = F P F^T + Q with f11 = 1
        t00 = f00 * p00 + f01 * p01
        t01 = f00 * p01 + f01 * p11
        t10 = f10 * p00 + p01
        t11 = f10 * p01 + p11
        q_step = self._q_rate * dt_s
        self._p00 = t00 * f00 + t01 * f01 + q_step
        self._p01 = t00 * f10 + t01
        self._p11 = t10 * f10 + t11 + q_step
        if self.roll_rad > math.pi:
            self.roll_rad -= 2.0 * math.pi
        elif self.roll_rad <= -math.pi:
            self.roll_rad += 2.0 * math.pi

    def update(self, ax_g: float, ay_g: float, az_g: float, dt_s: float) -> bool:
        """Correct with one accelerometer sample (dt_s: its sample period, which scales the
        per-sample measurement noise). Returns False when the sample was gated out."""
        norm = math.sqrt(ax_g * ax_g + ay_g * ay_g + az_g * az_g)
        if not math.isfinite(norm) or abs(norm - 1.0) > self.settings.accel_gate_g or dt_s <= 0:
            self.updates_skipped += 1
            return False
        z_roll = math.atan2(-ay_g, -az_g)
        z_pitch = math.atan2(ax_g, math.hypot(ay_g, az_g))
        v0 = z_roll - self.roll_rad
        if v0 > math.pi:
            v0 -= 2.0 * math.pi
        elif v0 < -math.pi:
            v0 += 2.0 * math.pi
        v1 = z_pitch - self.pitch_rad
        r = self._r_rate / dt_s
        p00, p01, p11 = self._p00, self._p01, self._p11
        s00, s01, s11 = p00 + r, p01, p11 + r
        det = s00 * s11 - s01 * s01
        # K = P S^-1
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        k00 = p00 * i00 + p01 * i01
        k01 = p00 * i01 + p01 * i11
        k10 = p01 * i00 + p11 * i01
        k11 = p01 * i01 + p11 * i11
        self.roll_rad += k00 * v0 + k01 * v1
        self.pitch_rad += k10 * v0 + k11 * v1
        # P = (I - K) P
        n00 = (1.0 - k00) * p00 - k01 * p01
        n01 = (1.0 - k00) * p01 - k01 * p11
        n11 = -k10 * p01 + (1.0 - k11) * p11
        self._p00, self._p01, self._p11 = n00, n01, n11
        return True

    def step(
        self,
        dt_s: float,
        p_dps: float,
        q_dps: float,
        r_dps: float,
        ax_g: float,
        ay_g: float,
        az_g: float,
    ) -> None:
        """predict(rates, dt_s) then update(accel); initialises on the first usable sample."""
        if not self.initialised:
            self.initialise(ax_g, ay_g, az_g)
            return
        self.predict(p_dps, q_dps, r_dps, dt_s)
        self.update(ax_g, ay_g, az_g, dt_s)

    def get_state(self) -> dict[str, Any]:
        return {
            "initialised": self.initialised,
            "roll_rad": self.roll_rad,
            "pitch_rad": self.pitch_rad,
            "P": [self._p00, self._p01, self._p11],
            "updates_skipped": self.updates_skipped,
            "settings": asdict(self.settings),
        }

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.initialised = bool(state["initialised"])
        self.roll_rad = float(state["roll_rad"])
        self.pitch_rad = float(state["pitch_rad"])
        self._p00, self._p01, self._p11 = (float(v) for v in state["P"])
        self.updates_skipped = int(state.get("updates_skipped", 0))


def run_tilt_ekf(
    t_s: ArrayLike,
    gyro_dps: ArrayLike,
    accel_g: ArrayLike,
    settings: TiltSettings | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(roll_deg, pitch_deg) per sample of a whole series, driving the EKF with trapezoid
    means of consecutive gyro samples (no bias removed)."""
    t = np.asarray(t_s, dtype=float)
    g = np.asarray(gyro_dps, dtype=float)
    a = np.asarray(accel_g, dtype=float)
    ekf = TiltEkf(settings)
    roll = np.empty(len(t))
    pitch = np.empty(len(t))
    for i in range(len(t)):
        if i == 0:
            dt, mean = 0.0, g[0]
        else:
            dt, mean = t[i] - t[i - 1], 0.5 * (g[i] + g[i - 1])
        ekf.step(dt, mean[0], mean[1], mean[2], a[i, 0], a[i, 1], a[i, 2])
        roll[i], pitch[i] = ekf.roll_deg, ekf.pitch_deg
    return roll, pitch
