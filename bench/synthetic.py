"""A tiny, exactly known drive on flat ground: no sensor bias, no noise.

Used to check every estimator's and every peer adapter's frame conventions (ENU vs NED, signs,
quaternion direction, declination) and as the benchmark's `clean` sanity drive when the simulated
world offers none. The car starts at rest, then drives at constant speed through a schedule of
constant-rate turns; the sensors read the exact specific force (gravity plus the car's
longitudinal and centripetal acceleration), angular rate and Earth field in the FRD body frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gyrogate.records import GpsSeries, ImuSeries

STANDARD_GRAVITY_MPS2 = 9.80665
EARTH_RADIUS_M = 6_371_008.8


@dataclass(frozen=True)
class CleanDrive:
    imu: ImuSeries
    gps: GpsSeries
    truth_heading_deg: np.ndarray  # per IMU sample, clockwise from true north, [0, 360)
    declination_deg: float


def clean_drive(
    duration_s: float = 120.0,
    rate_hz: float = 100.0,
    rest_s: float = 10.0,
    speed_mps: float = 10.0,
    accel_time_s: float = 5.0,
    initial_heading_deg: float = 30.0,
    turns: tuple[tuple[float, float, float], ...] = ((20.0, 15.0, 12.0), (50.0, -10.0, 18.0)),
    declination_deg: float = -14.0,
    field_gauss: float = 0.52,
    dip_deg: float = 66.0,
    lat0_deg: float = 42.34,
    lon0_deg: float = -71.09,
    gps_rate_hz: float = 1.0,
) -> CleanDrive:
    """Build the drive.

    duration_s: length (s). rate_hz: IMU rate (Hz). rest_s: standstill at the start (s).
    speed_mps: cruise speed (m/s), reached by a constant acceleration over accel_time_s (s).
    initial_heading_deg: true heading at rest (deg). turns: (start_s, rate_dps, length_s) each,
    yaw rate positive clockwise (a right turn). declination_deg: east positive (deg).
    field_gauss, dip_deg: the Earth field's magnitude (gauss) and inclination (deg, down).
    """
    n = round(duration_s * rate_hz)
    t = np.arange(n) / rate_hz
    rate_dps = np.zeros(n)
    for start_s, turn_dps, length_s in turns:
        rate_dps[(t >= start_s) & (t < start_s + length_s)] += turn_dps
    rate_dps[t < rest_s] = 0.0
    # Heading by exact integration of the piecewise-constant rate (left-point per step).
    heading = initial_heading_deg + np.concatenate([[0.0], np.cumsum(rate_dps[:-1]) / rate_hz])
    accel_mps2 = np.where((t >= rest_s) & (t < rest_s + accel_time_s), speed_mps / accel_time_s, 0)
    speed = np.clip((t - rest_s) / accel_time_s, 0.0, 1.0) * speed_mps

    psi = np.radians(heading)
    r_rad = np.radians(rate_dps)
    gyro_dps = np.column_stack([np.zeros(n), np.zeros(n), rate_dps])
    accel_g = np.column_stack(
        [accel_mps2 / STANDARD_GRAVITY_MPS2, speed * r_rad / STANDARD_GRAVITY_MPS2, -np.ones(n)]
    )
    dip = np.radians(dip_deg)
    decl = np.radians(declination_deg)
    m_north = field_gauss * np.cos(dip) * np.cos(decl)
    m_east = field_gauss * np.cos(dip) * np.sin(decl)
    # Level car: body = NED rotated by psi about down; body components of the NED field.
    mag = np.column_stack(
        [
            m_north * np.cos(psi) + m_east * np.sin(psi),
            -m_north * np.sin(psi) + m_east * np.cos(psi),
            np.full(n, field_gauss * np.sin(dip)),
        ]
    )
    imu = ImuSeries(t_s=t, gyro_dps=gyro_dps, accel_g=accel_g, mag_gauss=mag)

    north_m = np.concatenate([[0.0], np.cumsum(speed[:-1] * np.cos(psi[:-1])) / rate_hz])
    east_m = np.concatenate([[0.0], np.cumsum(speed[:-1] * np.sin(psi[:-1])) / rate_hz])
    step = round(rate_hz / gps_rate_hz)
    idx = np.arange(0, n, step)
    gps = GpsSeries(
        t_s=t[idx],
        lat_deg=lat0_deg + np.degrees(north_m[idx] / EARTH_RADIUS_M),
        lon_deg=lon0_deg
        + np.degrees(east_m[idx] / (EARTH_RADIUS_M * np.cos(np.radians(lat0_deg)))),
        speed_mps=speed[idx],
        cog_deg=np.mod(heading[idx], 360.0),
        valid=np.ones(len(idx), dtype=bool),
    )
    return CleanDrive(imu, gps, np.mod(heading, 360.0), declination_deg)
