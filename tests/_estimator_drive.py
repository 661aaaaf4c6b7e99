"""A small synthetic car drive with known truth, for the estimator tests.

Heading, pitch and roll are smooth functions of time; the sensors read the exact body rates,
specific force (gravity plus the car's longitudinal and centripetal acceleration) and Earth
field in FRD body axes, plus the errors asked for (gyro bias, white noise, magnetometer loss).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gyrogate.records import GpsSeries, ImuSeries

G_MPS2 = 9.80665
# Sofia: 0.48 gauss, dip 59.5 deg, declination 4.3 deg east.
FIELD_NED_GAUSS = np.array([0.2409, 0.0182, 0.4101])
DECLINATION_DEG = float(np.degrees(np.arctan2(FIELD_NED_GAUSS[1], FIELD_NED_GAUSS[0])))


@dataclass
class Drive:
    imu: ImuSeries
    gps: GpsSeries
    heading_deg: np.ndarray
    pitch_deg: np.ndarray
    roll_deg: np.ndarray


def _rot_nb(psi: np.ndarray, th: np.ndarray, ph: np.ndarray) -> np.ndarray:
    """(N, 3, 3) body-to-NED rotation of ZYX Euler angles (radians)."""
    cs, ss = np.cos(psi), np.sin(psi)
    ct, st = np.cos(th), np.sin(th)
    cp, sp = np.cos(ph), np.sin(ph)
    r = np.empty((len(psi), 3, 3))
    r[:, 0, 0] = ct * cs
    r[:, 0, 1] = sp * st * cs - cp * ss
    r[:, 0, 2] = cp * st * cs + sp * ss
    r[:, 1, 0] = ct * ss
    r[:, 1, 1] = sp * st * ss + cp * cs
    r[:, 1, 2] = cp * st * ss - sp * cs
    r[:, 2, 0] = -st
    r[:, 2, 1] = sp * ct
    r[:, 2, 2] = cp * ct
    return r


def make_drive(
    duration_s: float = 300.0,
    rate_hz: float = 100.0,
    rest_s: float = 5.0,
    speed_mps: float = 12.0,
    start_heading_deg: float = 350.0,
    turn_rate_dps: float = 9.0,
    turn_period_s: float = 40.0,
    tilt_amp_deg: float = 1.5,
    gyro_bias_dps: tuple[float, float, float] = (0.0, 0.0, 0.0),
    gyro_noise_dps: float = 0.0,
    mag_noise_gauss: float = 0.0,
    mag_loss: tuple[float, float] | None = None,
    seed: int = 1,
) -> Drive:
    """rest_s at rest, then constant speed through alternating left and right turns (yaw rate
    a smooth +-turn_rate_dps with period turn_period_s), over gently rolling and pitching road.
    gyro_noise_dps, mag_noise_gauss: white noise standard deviation per sample.
    mag_loss: (start_s, stop_s) during which mx, my, mz are NaN."""
    rng = np.random.default_rng(seed)
    n = round(duration_s * rate_hz)
    t = 1000.0 + np.arange(n) / rate_hz
    tau = t - t[0]
    moving = np.clip((tau - rest_s) / 5.0, 0.0, 1.0)  # 5 s ramp to speed
    yaw_rate = turn_rate_dps * moving * np.sin(2 * np.pi * tau / turn_period_s)
    psi = np.deg2rad(start_heading_deg) + np.deg2rad(np.cumsum(yaw_rate) / rate_hz)
    th = np.deg2rad(tilt_amp_deg) * moving * np.sin(2 * np.pi * tau / 23.0)
    ph = np.deg2rad(tilt_amp_deg) * moving * np.sin(2 * np.pi * tau / 17.0 + 1.0)
    dpsi = np.gradient(psi, t)
    dth = np.gradient(th, t)
    dph = np.gradient(ph, t)
    p = dph - dpsi * np.sin(th)
    q = dth * np.cos(ph) + dpsi * np.sin(ph) * np.cos(th)
    r = -dth * np.sin(ph) + dpsi * np.cos(ph) * np.cos(th)
    gyro = np.rad2deg(np.column_stack([p, q, r])) + np.asarray(gyro_bias_dps)
    v = speed_mps * moving
    dv = np.gradient(v, t)
    acc_n = np.column_stack(
        [
            dv * np.cos(psi) - v * dpsi * np.sin(psi),
            dv * np.sin(psi) + v * dpsi * np.cos(psi),
            np.zeros(n),
        ]
    )
    f_n = (acc_n - np.array([0.0, 0.0, G_MPS2])) / G_MPS2
    rnb = _rot_nb(psi, th, ph)
    accel = np.einsum("nji,nj->ni", rnb, f_n)
    mag = np.einsum("nji,j->ni", rnb, FIELD_NED_GAUSS)
    if gyro_noise_dps:
        gyro = gyro + rng.normal(0.0, gyro_noise_dps, gyro.shape)
    if mag_noise_gauss:
        mag = mag + rng.normal(0.0, mag_noise_gauss, mag.shape)
    if mag_loss is not None:
        mag[(tau >= mag_loss[0]) & (tau < mag_loss[1])] = np.nan
    imu = ImuSeries(t_s=t, gyro_dps=gyro, accel_g=accel, mag_gauss=mag)
    return Drive(
        imu=imu,
        gps=GpsSeries.empty(),
        heading_deg=np.mod(np.rad2deg(psi), 360.0),
        pitch_deg=np.rad2deg(th),
        roll_deg=np.rad2deg(ph),
    )
