"""The fused estimator on a synthetic drive whose truth is known exactly.

The drive: a car on a flat road at rest for 10 s, then a loop of straights and turns at
8-14 m/s; 100 Hz IMU with a constant (or drifting) gyro bias and white noise, a magnetometer
with a known field, GPS course and speed at 1 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gyrogate.records import GpsSeries, ImuSeries

FIELD_H_G = 0.22  # horizontal field, gauss
FIELD_V_G = 0.42  # vertical field (down), gauss
DIP_DEG = math.degrees(math.atan2(FIELD_V_G, FIELD_H_G))


@dataclass
class Drive:
    imu: ImuSeries
    gps: GpsSeries
    heading_deg: np.ndarray  # truth per IMU sample
    bias_dps: np.ndarray  # truth (N, 3)


def make_drive(
    duration_s: float = 300.0,
    rate_hz: float = 100.0,
    bias_dps: tuple[float, float, float] = (0.3, -0.2, 0.5),
    bias_drift_dps_per_s: float = 0.0,
    heading0_deg: float = 350.0,
    declination_deg: float = 0.0,
    mag_loss: tuple[float, float] | None = None,
    gps_loss: tuple[float, float] | None = None,
    gyro_noise_dps: float = 0.1,
    seed: int = 1,
) -> Drive:
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz)
    t = 1000.0 + np.arange(n) / rate_hz
    rel = t - t[0]
    # Speed: rest 10 s, ramp to cruise, gentle variation.
    speed = np.clip((rel - 10.0) * 2.0, 0.0, None)
    speed = np.minimum(speed, 11.0 + 3.0 * np.sin(rel / 23.0))
    # Yaw rate: turns of +-90 deg every 20 s while moving (both directions, so loops close).
    yaw_rate = np.zeros(n)
    phase = (rel - 20.0) % 20.0
    turning = (rel > 20.0) & (phase < 6.0)
    direction = np.where(((rel - 20.0) // 20.0) % 3 == 2, -1.0, 1.0)
    yaw_rate[turning] = 15.0 * direction[turning] * np.sin(np.pi * phase[turning] / 6.0) ** 2 * 2
    heading = heading0_deg + np.concatenate(
        ([0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) / rate_hz))
    )
    psi = np.radians(heading)
    bias = np.array(bias_dps)[None, :] + bias_drift_dps_per_s * rel[:, None]
    gyro = np.column_stack([np.zeros(n), np.zeros(n), yaw_rate]) + bias
    gyro += rng.normal(0.0, gyro_noise_dps, (n, 3))
    along = np.gradient(speed, rel)
    alat = speed * np.radians(yaw_rate)
    accel = np.column_stack([along / 9.80665, alat / 9.80665, -np.ones(n)])
    accel += rng.normal(0.0, 0.01, (n, 3))
    dec = math.radians(declination_deg)
    nx, ny = FIELD_H_G * math.cos(dec), FIELD_H_G * math.sin(dec)
    mag = np.column_stack(
        [
            nx * np.cos(psi) + ny * np.sin(psi),
            -nx * np.sin(psi) + ny * np.cos(psi),
            np.full(n, FIELD_V_G),
        ]
    )
    mag += rng.normal(0.0, 0.002, (n, 3))
    if mag_loss is not None:
        lost = (rel >= mag_loss[0]) & (rel < mag_loss[1])
        mag[lost] = np.nan
    step = int(rate_hz)
    gi = np.arange(0, n, step)
    gt = t[gi]
    north = np.cumsum(speed * np.cos(psi)) / rate_hz
    east = np.cumsum(speed * np.sin(psi)) / rate_hz
    lat = 42.0 + north[gi] / 111_320.0
    lon = -71.0 + east[gi] / (111_320.0 * math.cos(math.radians(42.0)))
    gspeed = np.abs(speed[gi] + rng.normal(0.0, 0.05, len(gi)))
    cog = (heading[gi] + rng.normal(0.0, 0.5, len(gi))) % 360.0
    valid = np.ones(len(gi), dtype=bool)
    if gps_loss is not None:
        rg = gt - t[0]
        valid[(rg >= gps_loss[0]) & (rg < gps_loss[1])] = False
    imu = ImuSeries(t, gyro, accel, mag)
    gps = GpsSeries(gt, lat, lon, gspeed, cog, valid)
    return Drive(imu, gps, heading % 360.0, bias)


def err_deg(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return (est - truth + 180.0) % 360.0 - 180.0


def score(out, drive: Drive, after_s: float = 30.0) -> tuple[float, float]:
    rel = drive.imu.t_s - drive.imu.t_s[0]
    e = err_deg(out.heading_deg, drive.heading_deg)[rel > after_s]
    return float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e)))
