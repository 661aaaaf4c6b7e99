"""Settings of the fused heading estimator: every parameter with its unit, meaning and default.

Noise figures are 1-sigma. "rts" is per square-root second (random-walk intensity). Each
field is a `gyrogate.settings.setting` with its unit and meaning in its metadata, so
`gyrogate.settings.describe(FusedParams)` lists them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from gyrogate.settings import setting


@dataclass(frozen=True)
class FusedParams:
    # --- Filter schedule ---------------------------------------------------------------------
    update_period_s: float = setting(
        0.2,
        unit="s",
        doc=(
            "Period of the filter's measurement updates (tilt, compass, GPS, standstill), "
            "seconds. Between updates the gyro is integrated sample by sample with frozen tilt "
            "coefficients."
        ),
    )
    history_s: float = setting(
        3.0,
        unit="s",
        doc=(
            "How far back the per-sample heading history reaches (for delayed GPS / compass), "
            "seconds."
        ),
    )
    max_gap_s: float = setting(
        1.0,
        unit="s",
        doc=(
            "A gap between samples longer than this is not integrated (a restart, a lost link), s."
        ),
    )
    gap_heading_sigma_deg: float = setting(
        20.0,
        unit="deg",
        doc="Heading uncertainty added for such a gap, at the least, deg.",
    )
    gap_yaw_rate_max_dps: float = setting(
        30.0,
        unit="deg/s",
        doc=(
            "What the car could have turned in a gap: anything within +-(this rate x the gap), as "
            "a uniform spread (sigma = rate x gap / sqrt(3)), up to the whole circle (103.9 deg). "
            "A car holds 30 deg/s only in a tight junction turn or a roundabout (a 90 deg turn in "
            "3 s); deg/s."
        ),
    )

    # --- Gyro ----------------------------------------------------------------------------------
    gyro_arw_deg_rts: float = setting(
        0.05,
        unit="deg/sqrt(s)",
        doc="Angle random walk of the gyro, deg/rts.",
    )
    gyro_bias_rw_dps_rts: float = setting(
        0.002,
        unit="deg/s/sqrt(s)",
        doc="Random walk of the gyro bias (in-run drift), deg/s/rts.",
    )
    gyro_bias_sigma0_dps: float = setting(
        1.0,
        unit="deg/s",
        doc="Initial uncertainty of each gyro bias, deg/s.",
    )
    gyro_scale_sigma0: float = setting(
        0.01,
        unit="fraction",
        doc="Initial uncertainty of the Z gyro scale-factor error, fraction (0.01 = 1 %).",
    )
    gyro_scale_rw_rts: float = setting(
        1e-5,
        unit="1/sqrt(s)",
        doc="Random walk of the Z gyro scale-factor error, fraction/rts.",
    )
    turn_noise_deg_per_deg: float = setting(
        0.002,
        unit="deg/deg",
        doc=(
            "Heading error per degree turned from the frozen-tilt projection of the gyro, deg/deg."
        ),
    )

    # --- Heading and offsets ------------------------------------------------------------------
    heading_sigma0_deg: float = setting(
        180.0,
        unit="deg",
        doc="Initial heading uncertainty before any compass or GPS course, deg.",
    )
    mount_sigma0_deg: float = setting(
        3.0,
        unit="deg",
        doc=(
            "Initial uncertainty of the mounting yaw left over (course minus IMU heading) when "
            "the mounting is given and the declination known. With an unknown declination the "
            "mount is folded into the magnetic offset (only the difference compass-minus-course "
            "is observable) and pinned at 0."
        ),
    )
    mount_unlearned_sigma0_deg: float = setting(
        180.0,
        unit="deg",
        doc=(
            "The same when the mounting is not given but learned: its yaw is unknown at the "
            "start (the box may sit any way round)."
        ),
    )
    mount_reframe_deg: float = setting(
        0.5,
        unit="deg",
        doc="The samples' rotation follows the learned mounting when they differ by this much.",
    )
    sigma_floor_deg: float = setting(
        0.4,
        unit="deg",
        doc=(
            "Added in quadrature to the reported heading sigma (never to the filter's own "
            "covariance): the errors it does not model, which do not average out over fixes (the "
            "course's bias at low speed, the side slip model, tilt errors through the compass), "
            "deg. Chosen on the tuning seeds so that the error stays within 2 sigma 95 % of the "
            "time."
        ),
    )
    mount_rw_deg_rts: float = setting(
        1e-4,
        unit="deg/sqrt(s)",
        doc="Random walk of the mounting yaw, deg/rts.",
    )
    mag_offset_sigma0_deg: float = setting(
        5.0,
        unit="deg",
        doc=(
            "Initial uncertainty of the compass offset (residual hard iron, declination error), "
            "deg, when the declination is given."
        ),
    )
    mag_offset_unknown_sigma0_deg: float = setting(
        90.0,
        unit="deg",
        doc="The same when the declination is not given (it is then learned as this offset), deg.",
    )
    mag_offset_rw_deg_rts: float = setting(
        0.005,
        unit="deg/sqrt(s)",
        doc="Random walk of the compass offset, deg/rts.",
    )

    # --- Tilt from the accelerometer ----------------------------------------------------------
    tilt_sigma0_deg: float = setting(
        5.0,
        unit="deg",
        doc="Initial roll/pitch uncertainty, deg.",
    )
    tilt_meas_sigma_deg: float = setting(
        1.5,
        unit="deg",
        doc="Tilt measurement noise of one averaged accelerometer update, deg.",
    )
    tilt_norm_deg_per_g: float = setting(
        200.0,
        unit="deg/g",
        doc="Extra tilt noise per g of specific-force norm away from 1 g, deg/g.",
    )
    car_accel_sigma_mps2: float = setting(
        0.3,
        unit="m/s^2",
        doc="Uncertainty of the car's own acceleration taken from GPS, at no acceleration.",
    )
    car_accel_sigma_frac: float = setting(
        0.3,
        unit="fraction",
        doc="The same uncertainty's growth: this fraction of the car's acceleration.",
    )
    tilt_no_gps_sigma_deg: float = setting(
        4.0,
        unit="deg",
        doc=(
            "Extra tilt noise while no recent GPS speed lets the car's accelerations be removed, "
            "deg."
        ),
    )
    tilt_gate_sigma: float = setting(
        5.0,
        unit="sigma",
        doc="Tilt innovations beyond this many sigma are rejected.",
    )

    # --- Standstill (zero-rate updates) -------------------------------------------------------
    still_gyro_std_dps: float = setting(
        1.5,
        unit="deg/s",
        doc="Gyro standard deviation (norm over axes) below which the car may be standing, deg/s.",
    )
    still_accel_std_g: float = setting(
        0.03,
        unit="g",
        doc="Accelerometer standard deviation (norm over axes) below which it may be standing, g.",
    )
    still_rate_dps: float = setting(
        0.05,
        unit="deg/s",
        doc=(
            "Without GPS: bias-corrected mean rate (norm) below which it may be standing, deg/s "
            "(strict: a slow creeping turn taken for standstill would corrupt the Z bias)."
        ),
    )
    still_speed_mps: float = setting(
        0.3,
        unit="m/s",
        doc="GPS speed below which the car may be standing, m/s.",
    )
    still_min_s: float = setting(
        1.5,
        unit="s",
        doc=(
            "How long the conditions must hold before zero-rate updates start, s (long enough "
            "that a car rolling to a stop, still turning a little behind a stale GPS speed, has "
            "stopped)."
        ),
    )
    zupt_sigma_dps: float = setting(
        0.005,
        unit="deg/s",
        doc="Floor of the zero-rate measurement noise (vibration, residual motion), deg/s.",
    )
    zero_rate_hold_s: float = setting(
        1.0,
        unit="s",
        doc=(
            "The heading filter's zero-rate updates (the z bias) are applied this long after "
            "their samples, and dropped if the standstill ends within that time, s. A car "
            "pulling away is still taken for standing for a moment (the GPS speed is a fix "
            "behind, the gyro still quiet), and those updates, taken while it starts to turn, "
            "pulled the z bias by up to 0.02 deg/s just before GPS-dark minutes. 0: at once."
        ),
    )

    # --- GPS course over ground ---------------------------------------------------------------
    cog_min_speed_mps: float = setting(
        3.0,
        unit="m/s",
        doc="Speed below which the course is not used, m/s.",
    )
    cog_sigma_deg: float = setting(
        0.8,
        unit="deg",
        doc="Base course noise, deg.",
    )
    cog_vel_sigma_mps: float = setting(
        0.15,
        unit="m/s",
        doc="GPS velocity noise (course noise = atan(this / speed)), m/s.",
    )
    cog_slip_deg_per_dps: float = setting(
        0.04,
        unit="deg/(deg/s)",
        doc="Unmodelled side slip: extra course noise per deg/s of yaw rate, deg/(deg/s).",
    )
    gps_latency_s: float = setting(
        0.1,
        unit="s",
        doc=(
            "Latency of the GPS course (it describes the car this long before the fix time): "
            "initial value, s. It is learned online from turns."
        ),
    )
    gps_latency_sigma_s: float = setting(
        0.15,
        unit="s",
        doc="Initial uncertainty of the GPS course latency.",
    )
    gps_latency_max_s: float = setting(
        1.0,
        unit="s",
        doc="Largest GPS course latency allowed.",
    )
    slip_lever_sigma0_m: float = setting(
        2.0,
        unit="m",
        doc=(
            "Initial uncertainty of the slip lever: the GPS antenna sits this far ahead of the "
            "rear axle, so course = heading + lever x yaw rate / speed (learned from turns)."
        ),
    )
    slip_lever_max_m: float = setting(
        5.0,
        unit="m",
        doc="Largest magnitude of the slip lever allowed.",
    )
    cog_gate_sigma: float = setting(
        3.5,
        unit="sigma",
        doc=(
            "Course innovations beyond this many sigma are rejected. The flanks of a multipath "
            "burst (the course a few degrees off as the reflection comes and goes) lie at 3-6 "
            "sigma; at 5 they were taken and moved the z bias."
        ),
    )
    cog_reverse_deg: float = setting(
        150.0,
        unit="deg",
        doc="A course further than this from a well-known heading means reversing; not used, deg.",
    )
    cog_reject_reset: int = setting(
        5,
        unit="count",
        doc=(
            "After this many rejected courses in a row, spanning at least cog_reject_reset_s "
            "from the first of them (an unbroken streak: cog_reject_gap_s), the heading "
            "uncertainty is reopened. The time keeps a "
            "multipath burst in town (the course off by tens of degrees for a few seconds, then "
            "back) from reopening the heading and pulling it onto the reflected course: only a "
            "contradiction that lasts longer than such a burst does, s."
        ),
    )
    cog_reject_reset_s: float = setting(
        15.0,
        unit="s",
        doc=(
            "After this many rejected courses in a row, spanning at least cog_reject_reset_s "
            "from the first of them (an unbroken streak: cog_reject_gap_s), the heading "
            "uncertainty is reopened. The time keeps a "
            "multipath burst in town (the course off by tens of degrees for a few seconds, then "
            "back) from reopening the heading and pulling it onto the reflected course: only a "
            "contradiction that lasts longer than such a burst does, s."
        ),
    )
    cog_burst_margin_s: float = setting(
        1.0,
        unit="s",
        min=0.0,
        # held this long, plus the course's latency (gps_latency_max_s) and a filter update,
        # its time of validity must still be inside the heading history (history_s)
        max=1.5,
        doc=(
            "A course inside the gate is held this long and dropped if a rejected course "
            "comes within it, and a course this soon after a rejected one is dropped: the "
            "rising and falling flanks of a multipath burst (a few degrees off, inside the "
            "gate) go with its rejected peak instead of pulling the z bias, s. 0: every "
            "course inside the gate is taken at once."
        ),
    )
    cog_hold_max_sigma_deg: float = setting(
        5.0,
        unit="deg",
        doc=(
            "Courses are held (cog_burst_margin_s) only while the heading's sigma is below "
            "this; a heading more open than that (a cold start, a gap in the samples) takes "
            "the next course at once, deg."
        ),
    )
    cog_reject_gap_s: float = setting(
        3.0,
        unit="s",
        doc=(
            "Rejected courses count as one streak (cog_reject_reset, cog_reject_reset_s) only "
            "while no more than this passes between two courses weighed: a stop or a GPS gap "
            "starts a new streak, s. Counted from the last course taken instead, rejections "
            "before a stop and the biased course of pulling away reopened the heading onto "
            "a course 30 deg off."
        ),
    )
    gps_timeout_s: float = setting(
        2.5,
        unit="s",
        doc="A GPS fix older than this no longer counts as 'GPS present' (speed, standstill), s.",
    )

    # --- Magnetometer -------------------------------------------------------------------------
    mag_sigma_min_deg: float = setting(
        1.0,
        unit="deg",
        doc="Floor of the compass error, deg.",
    )
    mag_sigma0_deg: float = setting(
        3.0,
        unit="deg",
        doc="Compass error assumed before it has been judged against GPS, deg.",
    )
    mag_sigma_max_deg: float = setting(
        30.0,
        unit="deg",
        doc="Ceiling of the judged compass error, deg.",
    )
    mag_corr_time_s: float = setting(
        30.0,
        unit="s",
        doc=(
            "Correlation time of compass errors, s: one update's noise is inflated so that the "
            "filter does not average correlated errors as if they were independent."
        ),
    )
    mag_judge_time_s: float = setting(
        60.0,
        unit="s",
        doc=(
            "Time constant of the online judgement of the compass error (innovation statistics), s."
        ),
    )
    mag_judge_heading_sigma_deg: float = setting(
        2.0,
        unit="deg",
        doc="The compass is judged only while the heading is known better than this, deg.",
    )
    mag_norm_tol: float = setting(
        0.03,
        doc="Field-norm tolerance against the expected (or learned) field, fraction.",
    )
    mag_dip_tol_deg: float = setting(
        2.5,
        unit="deg",
        doc="Dip-angle tolerance against the expected (or learned) dip, deg.",
    )
    mag_norm_err_weight: float = setting(
        1.0,
        unit="fraction",
        doc=(
            "A field off the expected norm by a fraction f, though within mag_norm_tol, adds "
            "(this x f / cos(dip)) rad to the compass error in quadrature: what a disturbance "
            "in any direction that changes the norm by f turns the heading by, about. The onset "
            "of a disturbance is seen in the norm before it passes the tolerance. 0: none, "
            "fraction."
        ),
    )
    mag_ref_time_s: float = setting(
        120.0,
        unit="s",
        doc="Time constant of the learned field reference (norm, dip) when none is given, s.",
    )
    mag_ref_warmup_s: float = setting(
        5.0,
        unit="s",
        doc="Learning time before the learned reference is used to reject, s.",
    )
    mag_gate_sigma: float = setting(
        4.0,
        unit="sigma",
        doc="Compass innovations beyond this many sigma are rejected.",
    )

    # --- Online hard-iron calibration ----------------------------------------------------------
    magcal_enabled: bool = setting(
        True,
        doc="Whether to learn the hard iron online (while GPS holds the heading).",
    )
    magcal_period_s: float = setting(
        0.5,
        unit="s",
        doc="At most one calibration update per this period, s.",
    )
    magcal_hard_sigma0_gauss: float = setting(
        0.15,
        unit="gauss",
        doc="Initial uncertainty of each hard-iron component, gauss.",
    )
    magcal_field_sigma0_gauss: float = setting(
        0.6,
        unit="gauss",
        doc=(
            "Initial uncertainty of each local field component when the field is not given, gauss."
        ),
    )
    magcal_meas_sigma_gauss: float = setting(
        0.01,
        unit="gauss",
        doc=(
            "Field measurement noise of one calibration update (noise, soft iron, attitude), gauss."
        ),
    )
    magcal_rw_gauss_rts: float = setting(
        2e-5,
        unit="gauss/sqrt(s)",
        doc="Random walk of the calibration states, gauss/rts.",
    )
    magcal_gate_chi2: float = setting(
        30.0,
        unit="chi-square",
        doc="Chi-square (3 dof) above which a field sample is not used for calibration.",
    )
    magcal_heading_sigma_deg: float = setting(
        1.5,
        unit="deg",
        doc="The calibration learns only while the heading is known better than this, deg.",
    )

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
