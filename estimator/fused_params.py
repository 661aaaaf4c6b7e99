"""Settings of the fused heading estimator: every parameter with its unit, meaning and default.

Noise figures are 1-sigma. "rts" is per square-root second (random-walk intensity).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any


@dataclass(frozen=True)
class FusedParams:
    # --- Filter schedule ---------------------------------------------------------------------
    # Period of the filter's measurement updates (tilt, compass, GPS, standstill), seconds.
    # Between updates the gyro is integrated sample by sample with frozen tilt coefficients.
    update_period_s: float = 0.2
    # How far back the per-sample heading history reaches (for delayed GPS / compass), seconds.
    history_s: float = 3.0
    # A gap between samples longer than this is not integrated (a restart, a lost link), s.
    max_gap_s: float = 1.0
    # Heading uncertainty added for such a gap, at the least, deg.
    gap_heading_sigma_deg: float = 20.0
    # What the car could have turned in a gap: anything within +-(this rate x the gap), as a
    # uniform spread (sigma = rate x gap / sqrt(3)), up to the whole circle (103.9 deg). A car
    # holds 30 deg/s only in a tight junction turn or a roundabout (a 90 deg turn in 3 s);
    # deg/s.
    gap_yaw_rate_max_dps: float = 30.0

    # --- Gyro ----------------------------------------------------------------------------------
    # Angle random walk of the gyro, deg/rts.
    gyro_arw_deg_rts: float = 0.05
    # Random walk of the gyro bias (in-run drift), deg/s/rts.
    gyro_bias_rw_dps_rts: float = 0.002
    # Initial uncertainty of each gyro bias, deg/s.
    gyro_bias_sigma0_dps: float = 1.0
    # Initial uncertainty of the Z gyro scale-factor error, fraction (0.01 = 1 %).
    gyro_scale_sigma0: float = 0.01
    # Random walk of the Z gyro scale-factor error, fraction/rts.
    gyro_scale_rw_rts: float = 1e-5
    # Heading error per degree turned from the frozen-tilt projection of the gyro, deg/deg.
    turn_noise_deg_per_deg: float = 0.002

    # --- Heading and offsets ------------------------------------------------------------------
    # Initial heading uncertainty before any compass or GPS course, deg.
    heading_sigma0_deg: float = 180.0
    # Initial uncertainty of the IMU-to-car mounting yaw (course minus IMU heading), deg, when
    # the declination is known. With an unknown declination the mount is folded into the
    # magnetic offset (only the difference compass-minus-course is observable) and pinned at 0.
    mount_sigma0_deg: float = 3.0
    # Added in quadrature to the reported heading sigma (never to the filter's own covariance):
    # the errors it does not model, which do not average out over fixes (the course's bias at
    # low speed, the side slip model, tilt errors through the compass), deg. Chosen on the
    # tuning seeds so that the error stays within 2 sigma 95 % of the time.
    sigma_floor_deg: float = 0.4
    # Random walk of the mounting yaw, deg/rts.
    mount_rw_deg_rts: float = 1e-4
    # Initial uncertainty of the compass offset (residual hard iron, declination error), deg,
    # when the declination is given.
    mag_offset_sigma0_deg: float = 5.0
    # The same when the declination is not given (it is then learned as this offset), deg.
    mag_offset_unknown_sigma0_deg: float = 90.0
    # Random walk of the compass offset, deg/rts.
    mag_offset_rw_deg_rts: float = 0.005

    # --- Tilt from the accelerometer ----------------------------------------------------------
    # Initial roll/pitch uncertainty, deg.
    tilt_sigma0_deg: float = 5.0
    # Tilt measurement noise of one averaged accelerometer update, deg.
    tilt_meas_sigma_deg: float = 1.5
    # Extra tilt noise per g of specific-force norm away from 1 g, deg/g.
    tilt_norm_deg_per_g: float = 200.0
    # Uncertainty of the car's own acceleration taken from GPS, m/s^2, plus a fraction of it.
    car_accel_sigma_mps2: float = 0.3
    car_accel_sigma_frac: float = 0.3
    # Extra tilt noise while no recent GPS speed lets the car's accelerations be removed, deg.
    tilt_no_gps_sigma_deg: float = 4.0
    # Tilt innovations beyond this many sigma are rejected.
    tilt_gate_sigma: float = 5.0

    # --- Standstill (zero-rate updates) -------------------------------------------------------
    # Gyro standard deviation (norm over axes) below which the car may be standing, deg/s.
    still_gyro_std_dps: float = 1.5
    # Accelerometer standard deviation (norm over axes) below which it may be standing, g.
    still_accel_std_g: float = 0.03
    # Without GPS: bias-corrected mean rate (norm) below which it may be standing, deg/s
    # (strict: a slow creeping turn taken for standstill would corrupt the Z bias).
    still_rate_dps: float = 0.05
    # GPS speed below which the car may be standing, m/s.
    still_speed_mps: float = 0.3
    # How long the conditions must hold before zero-rate updates start, s (long enough that a
    # car rolling to a stop, still turning a little behind a stale GPS speed, has stopped).
    still_min_s: float = 1.5
    # Floor of the zero-rate measurement noise (vibration, residual motion), deg/s.
    zupt_sigma_dps: float = 0.005

    # --- GPS course over ground ---------------------------------------------------------------
    # Speed below which the course is not used, m/s.
    cog_min_speed_mps: float = 3.0
    # Base course noise, deg.
    cog_sigma_deg: float = 0.8
    # GPS velocity noise (course noise = atan(this / speed)), m/s.
    cog_vel_sigma_mps: float = 0.15
    # Unmodelled side slip: extra course noise per deg/s of yaw rate, deg/(deg/s).
    cog_slip_deg_per_dps: float = 0.04
    # Latency of the GPS course (it describes the car this long before the fix time): initial
    # value, s. It is learned online from turns.
    gps_latency_s: float = 0.1
    # Initial uncertainty of that latency, s, and the largest value allowed, s.
    gps_latency_sigma_s: float = 0.15
    gps_latency_max_s: float = 1.0
    # Kinematic side slip: the GPS antenna / reference point sits this far ahead of the rear
    # axle, so course = heading + lever x yaw rate / speed. Learned online from turns;
    # initial uncertainty, m, and largest magnitude, m.
    slip_lever_sigma0_m: float = 2.0
    slip_lever_max_m: float = 5.0
    # Course innovations beyond this many sigma are rejected.
    cog_gate_sigma: float = 5.0
    # A course further than this from a well-known heading means reversing; not used, deg.
    cog_reverse_deg: float = 150.0
    # After this many rejected courses in a row, spanning at least cog_reject_reset_s since the
    # last course taken, the heading uncertainty is reopened. The time keeps a multipath burst
    # in town (the course off by tens of degrees for a few seconds, then back) from reopening
    # the heading and pulling it onto the reflected course: only a contradiction that lasts
    # longer than such a burst does, s.
    cog_reject_reset: int = 5
    cog_reject_reset_s: float = 15.0
    # A GPS fix older than this no longer counts as "GPS present" (speed, standstill), s.
    gps_timeout_s: float = 2.5

    # --- Magnetometer -------------------------------------------------------------------------
    # Floor of the compass error, deg.
    mag_sigma_min_deg: float = 1.0
    # Compass error assumed before it has been judged against GPS, deg.
    mag_sigma0_deg: float = 3.0
    # Ceiling of the judged compass error, deg.
    mag_sigma_max_deg: float = 30.0
    # Correlation time of compass errors, s: one update's noise is inflated so that the filter
    # does not average correlated errors as if they were independent.
    mag_corr_time_s: float = 30.0
    # Time constant of the online judgement of the compass error (innovation statistics), s.
    mag_judge_time_s: float = 60.0
    # The compass is judged only while the heading is known better than this, deg.
    mag_judge_heading_sigma_deg: float = 2.0
    # Field-norm tolerance against the expected (or learned) field, fraction.
    mag_norm_tol: float = 0.03
    # Dip-angle tolerance against the expected (or learned) dip, deg.
    mag_dip_tol_deg: float = 2.5
    # Time constant of the learned field reference (norm, dip) when none is given, s.
    mag_ref_time_s: float = 120.0
    # Learning time before the learned reference is used to reject, s.
    mag_ref_warmup_s: float = 5.0
    # Compass innovations beyond this many sigma are rejected.
    mag_gate_sigma: float = 4.0

    # --- Online hard-iron calibration ----------------------------------------------------------
    # Whether to learn the hard iron online (while GPS holds the heading).
    magcal_enabled: bool = True
    # At most one calibration update per this period, s.
    magcal_period_s: float = 0.5
    # Initial uncertainty of each hard-iron component, gauss.
    magcal_hard_sigma0_gauss: float = 0.15
    # Initial uncertainty of each local field component when the field is not given, gauss.
    magcal_field_sigma0_gauss: float = 0.6
    # Field measurement noise of one calibration update (noise, soft iron, attitude), gauss.
    magcal_meas_sigma_gauss: float = 0.01
    # Random walk of the calibration states, gauss/rts.
    magcal_rw_gauss_rts: float = 2e-5
    # Chi-square (3 dof) above which a field sample is not used for calibration.
    magcal_gate_chi2: float = 30.0
    # The calibration learns only while the heading is known better than this, deg.
    magcal_heading_sigma_deg: float = 1.5

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> FusedParams:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown fused parameter(s): {', '.join(unknown)}")
        # Annotations are strings here (postponed evaluation).
        conv = {"int": int, "bool": bool, "float": float}
        types = {f.name: str(f.type) for f in fields(cls)}
        return cls(**{k: conv[types[k]](v) for k, v in values.items()})

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)
