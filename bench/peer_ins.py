"""The GPS-aided peer: pyins 1.0 (package `python-ins`), its feedback EKF
`pyins.filters.run_feedback_filter`.

Configured for a land vehicle as pyins documents its pieces:

- strapdown integration of the IMU's increments (`strapdown.compute_increments_from_imu`,
  'rate' sensors, rad/s and m/s^2, body axes forward-right-down);
- GNSS position (`measurements.Position`) and NED velocity (`measurements.NedVelocity`) at every
  valid fix; our receivers give no vertical velocity or usable altitude, so the horizontal
  filter (`with_altitude=False`);
- the land vehicle's non-holonomic constraint, body lateral and vertical velocity near zero
  (`NonHolonomic` below, a custom `measurements.Measurement`), at `nhc_rate_hz`, with or
  without GPS: it is what an INS on wheels uses to hold its heading while GPS is dark;
- gyro and accelerometer bias states (`inertial_sensor.EstimationModel` with `bias_sd`,
  `noise` and `bias_walk` from the sensor's specification: the drive tells them).

It has no magnetometer, so it starts at the first valid fix faster than `start_speed_mps`, with
the GPS course as its heading (`azimuth_sd_deg`) and GPS velocity, and reports NaN before then.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

STANDARD_GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True)
class InsSensorSpec:
    """The IMU's specification as the filter's sensor models want it (datasheet or simulator
    settings): white noise densities, initial bias scales and in-run bias stability."""

    gyro_noise_dps_rthz: float = 0.05
    gyro_bias_dps: float = 0.3
    gyro_bias_instability_dps: float = 0.007
    accel_noise_mg_rthz: float = 0.5
    accel_bias_mg: float = 10.0
    accel_bias_instability_mg: float = 0.2
    # The time over which the bias instability is reached by a random walk, s.
    instability_time_s: float = 300.0
    # The gyro bias's drift with temperature (coefficient x warm-up / its time constant) as a
    # further random walk, deg/s/rts.
    gyro_temp_walk_dps_rts: float = 0.0


# VectorNav VN-100 datasheet: gyro noise 0.0035 deg/s/rtHz, in-run bias 10 deg/h; accelerometer
# noise 0.14 mg/rtHz, in-run bias < 0.04 mg; initial biases of a factory-calibrated unit.
VN100_SPEC = InsSensorSpec(
    gyro_noise_dps_rthz=0.0035,
    gyro_bias_dps=0.05,
    gyro_bias_instability_dps=10.0 / 3600.0,
    accel_noise_mg_rthz=0.14,
    accel_bias_mg=5.0,
    accel_bias_instability_mg=0.04,
)


@dataclass(frozen=True)
class InsOptions:
    """position_sd_m, velocity_sd_mps: the receiver's 1-sigma (u-blox 6: 2.5 m CEP, 0.1 m/s);
    nhc_sd_mps: how far the car's body lateral / vertical velocity strays from zero (side slip
    and suspension); start_speed_mps: the first fix faster than this starts the filter;
    azimuth_sd_deg: the initial heading's 1-sigma (course from a 0.1 m/s velocity at > 5 m/s);
    level_sd_deg: initial roll / pitch 1-sigma (levelled from the accelerometer while moving)."""

    position_sd_m: float = 2.5
    velocity_sd_mps: float = 0.1
    nhc_sd_mps: float = 0.2
    nhc_rate_hz: float = 1.0
    start_speed_mps: float = 5.0
    azimuth_sd_deg: float = 5.0
    level_sd_deg: float = 3.0
    time_step_s: float = 1.0


def _nonholonomic_class():
    from pyins import measurements, transform
    from pyins.util import RPH_COLS, VEL_COLS

    class NonHolonomic(measurements.Measurement):
        """Body lateral and vertical velocity are zero (with `sd`): a car does not slide
        sideways or leave the road. data: a DataFrame indexed by the times to apply it."""

        def __init__(self, data, sd):
            super().__init__(data)
            self.R = sd**2 * np.eye(2)
            self._times = set(data.index.tolist())

        def compute_matrices(self, time, pva, error_model):
            if time not in self._times:
                return None
            mat_nb = transform.mat_from_rph(pva[RPH_COLS])
            vel_n = np.asarray(pva[VEL_COLS], dtype=float)
            z = (mat_nb.T @ vel_n)[1:]
            h = error_model.body_velocity_error_jacobian(pva)[1:]
            return z, h, self.R

    return NonHolonomic


def start_index(gps: GpsSeries, start_speed_mps: float) -> int | None:
    """Row of the first valid fix faster than start_speed_mps with a course, or None."""
    ok = (
        gps.valid
        & np.isfinite(gps.cog_deg)
        & np.isfinite(gps.lat_deg)
        & (np.nan_to_num(gps.speed_mps) > start_speed_mps)
    )
    rows = np.flatnonzero(ok)
    return int(rows[0]) if len(rows) else None


def run_ins(
    imu: ImuSeries,
    gps: GpsSeries,
    spec: InsSensorSpec,
    declination_deg: float | None = 0.0,
    opts: InsOptions | None = None,
) -> HeadingSeries:
    """Heading (true, clockwise from north) of pyins' feedback EKF on one drive.
    declination_deg is unused (no magnetometer) and kept for the common peer signature."""
    import pandas as pd
    from pyins import filters, inertial_sensor, measurements, strapdown
    from pyins.util import ACCEL_COLS, GYRO_COLS

    del declination_deg
    opts = opts or InsOptions()
    n = len(imu)
    nan = np.full(n, np.nan)
    out = HeadingSeries(
        imu.t_s.copy(), nan.copy(), nan.copy(), nan.copy(), np.full((n, 3), np.nan), nan.copy()
    )
    k0 = start_index(gps, opts.start_speed_mps)
    if k0 is None:
        return out
    t_start = float(gps.t_s[k0])

    keep = np.isfinite(imu.gyro_dps).all(axis=1) & np.isfinite(imu.accel_g).all(axis=1)
    keep &= imu.t_s >= t_start - 1.0
    t = imu.t_s[keep]
    if len(t) < 10:
        return out
    frame = pd.DataFrame(
        np.hstack((np.radians(imu.gyro_dps[keep]), imu.accel_g[keep] * STANDARD_GRAVITY_MPS2)),
        index=t,
        columns=GYRO_COLS + ACCEL_COLS,
    )
    increments = strapdown.compute_increments_from_imu(frame, "rate")
    increments = increments[increments.index > t_start]
    if len(increments) < 2:
        return out

    # Level from the mean specific force over the second before the start (the car is
    # accelerating: hence level_sd_deg).
    f = imu.accel_g[keep][(t >= t_start - 1.0) & (t <= t_start)].mean(axis=0)
    roll0 = float(np.degrees(np.arctan2(-f[1], -f[2])))
    pitch0 = float(np.degrees(np.arctan2(f[0], np.hypot(f[1], f[2]))))
    v0, c0 = float(gps.speed_mps[k0]), float(np.radians(gps.cog_deg[k0]))
    initial = pd.Series(
        {
            "lat": float(gps.lat_deg[k0]),
            "lon": float(gps.lon_deg[k0]),
            "alt": 0.0,
            "VN": v0 * np.cos(c0),
            "VE": v0 * np.sin(c0),
            "VD": 0.0,
            "roll": roll0,
            "pitch": pitch0,
            "heading": float(np.degrees(c0)) % 360.0,
        },
        name=t_start,
    )

    fixes = (
        gps.valid
        & np.isfinite(gps.lat_deg)
        & np.isfinite(gps.lon_deg)
        & np.isfinite(gps.speed_mps)
        & (gps.t_s > t_start)
    )
    cog = np.radians(np.nan_to_num(gps.cog_deg[fixes]))
    spd = gps.speed_mps[fixes]
    tf = gps.t_s[fixes]
    pos = pd.DataFrame({"lat": gps.lat_deg[fixes], "lon": gps.lon_deg[fixes], "alt": 0.0}, index=tf)
    vel = pd.DataFrame({"VN": spd * np.cos(cog), "VE": spd * np.sin(cog), "VD": 0.0}, index=tf)
    t_end = float(increments.index[-1])
    t_nhc = np.arange(t_start + 1.0 / opts.nhc_rate_hz, t_end, 1.0 / opts.nhc_rate_hz)
    nhc = _nonholonomic_class()(pd.DataFrame({"VY": 0.0, "VZ": 0.0}, index=t_nhc), opts.nhc_sd_mps)

    walk_g = np.radians(
        np.hypot(
            spec.gyro_bias_instability_dps / np.sqrt(spec.instability_time_s),
            spec.gyro_temp_walk_dps_rts,
        )
    )
    gyro_model = inertial_sensor.EstimationModel(
        bias_sd=np.radians(spec.gyro_bias_dps),
        noise=np.radians(spec.gyro_noise_dps_rthz),
        bias_walk=walk_g,
    )
    mg = 1e-3 * STANDARD_GRAVITY_MPS2
    accel_model = inertial_sensor.EstimationModel(
        bias_sd=spec.accel_bias_mg * mg,
        noise=spec.accel_noise_mg_rthz * mg,
        bias_walk=spec.accel_bias_instability_mg * mg / np.sqrt(spec.instability_time_s),
    )
    result = filters.run_feedback_filter(
        initial,
        opts.position_sd_m,
        opts.velocity_sd_mps,
        opts.level_sd_deg,
        opts.azimuth_sd_deg,
        increments,
        gyro_model,
        accel_model,
        measurements=[
            measurements.Position(pos, opts.position_sd_m),
            measurements.NedVelocity(vel, opts.velocity_sd_mps),
            nhc,
        ],
        time_step=opts.time_step_s,
        with_altitude=False,
    )
    traj = result.trajectory
    tt = np.asarray(traj.index, dtype=float)
    inside = (imu.t_s >= tt[0]) & (imu.t_s <= tt[-1])
    for col, dest in (
        ("heading", out.heading_deg),
        ("pitch", out.pitch_deg),
        ("roll", out.roll_deg),
    ):
        vals = np.asarray(traj[col], dtype=float)
        u = np.degrees(np.unwrap(np.radians(vals)))
        dest[inside] = np.interp(imu.t_s[inside], tt, u)
    out.heading_deg[:] = np.mod(out.heading_deg, 360.0)
    sd = result.trajectory_sd
    if "heading" in sd:
        out.heading_sigma_deg[inside] = np.interp(
            imu.t_s[inside],
            np.asarray(sd.index, dtype=float),
            np.asarray(sd["heading"], dtype=float),
        )
    return out
