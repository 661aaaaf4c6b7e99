"""The fused estimator's whole learned state, in one dataclass saved and restored as a whole.

`FusedState.to_dict()` is the saved format (JSON values only: NaN and infinities become
null); `FusedState.from_dict()` judges a saved mapping with `check_state` before any of it is
used, so a state that fails leaves the estimator as it was. States saved before a field was
added still load: every field added since version 1 has a default here and is optional in
`check_state`.

The indices of the filters' state vectors and of the sample buffer's columns are named here,
so that the filters read `p[H.PSI, H.MOUNT]` rather than `p[0, 4]`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gyrogate.estimator.api import EstimatorContext, InvalidStateError
from gyrogate.estimator.fused_magcal import MagCalibrator
from gyrogate.estimator.fused_magcheck import MagMonitor
from gyrogate.estimator.fused_params import FusedParams
from gyrogate.estimator.mounting import MountingLearner
from gyrogate.estimator.state_check import StateReader
from gyrogate.floats import finite_or_none

STATE_VERSION = 1


class T:
    """States of the tilt filter: roll, pitch (deg), gyro bias x, y (deg/s)."""

    ROLL = 0
    PITCH = 1
    BIAS_X = 2
    BIAS_Y = 3
    N = 4


class H:
    """States of the heading filter."""

    PSI = 0  # IMU heading, true, deg
    BIAS_Z = 1  # gyro z bias, deg/s
    SCALE_Z = 2  # gyro z scale-factor error, fraction
    MAG_OFFSET = 3  # compass offset (residual iron, declination), deg
    MOUNT = 4  # course minus IMU heading, deg
    LATENCY = 5  # GPS course latency, s
    LEVER = 6  # antenna ahead of the rear axle (kinematic side slip), m
    N = 7


class B:
    """Columns of the buffer of samples since the last filter update."""

    T = 0  # sample time, s
    GYRO = 1  # gyro x, y, z, deg/s (3 columns)
    ACCEL = 4  # specific force x, y, z, g (3 columns; NaN: missing)
    MAG = 7  # field x, y, z, gauss (3 columns; NaN: missing)
    YAW = 10  # integrated gyro heading after the sample, deg
    N = 11


# Bounds of a restorable state: wide enough for any real drive, far from float overflow.
_T_ABS_S = 1e11  # sample times (UTC Unix seconds, or a simulation's)
_ANGLE_ABS_DEG = 1e9  # unwrapped integrated angles
_RATE_ABS_DPS = 1e4  # gyro rates and biases
_BIG = 1e12
_TILT_BOUND = np.array([360.0, 360.0, _RATE_ABS_DPS, _RATE_ABS_DPS])
_HEADING_BOUND = np.array([_ANGLE_ABS_DEG, _RATE_ABS_DPS, 10.0, 360.0, 360.0, 60.0, 1e3])
# t, gyro (3), accel (3), mag (3), yaw: accel and mag may be missing (NaN) in a sample.
_BUF_NAN_OK = np.array([False] * 4 + [True] * 6 + [False])
_BUF_BOUND = np.array([_T_ABS_S] + [_RATE_ABS_DPS] * 3 + [_BIG] * 6 + [_ANGLE_ABS_DEG])

COUNT_NAMES = (
    "cog_used",
    "cog_rejected",
    "cog_near_rejected",
    "gps_stale",
    "gps_repeated",
    "zupt",
    "zupt_dropped",
    "no_fix",
    "gaps",
    "cog_reverse",
    "clock_resets",
    "mount_reframes",
    "mount_changes",
)


def check_state(state: Any) -> None:
    """Raise InvalidStateError unless `state` is a fused state that from_dict may restore:
    every field present, of the right shape, finite (NaN only where a sample may lack a
    value) and within range. The one place a saved state is judged."""
    r = StateReader(state)
    version = state.get("version") if isinstance(state, Mapping) else None
    if version != STATE_VERSION:
        raise InvalidStateError(f"fused state version {version!r} not supported")
    r.flag("started")
    for name in ("t0", "t_prev", "t_step"):
        r.number(name, -_T_ABS_S, _T_ABS_S)
    r.number("j_prev", -_BIG, _BIG)
    r.array("g_prev", (3,), _RATE_ABS_DPS)
    r.number("yaw_int", -_ANGLE_ABS_DEG, _ANGLE_ABS_DEG)
    r.number("yaw_int_step", -_ANGLE_ABS_DEG, _ANGLE_ABS_DEG)
    r.array("tilt_x", (T.N,), _TILT_BOUND)
    r.covariance("tilt_p", T.N)
    r.array("heading_x", (H.N,), _HEADING_BOUND)
    r.covariance("heading_p", H.N)
    r.array("buf", (-1, B.N), _BUF_BOUND, nan_ok=_BUF_NAN_OK)
    r.array("coef", (4,), 1e6)
    r.array("hist", (-1, 2), np.array([_T_ABS_S, _ANGLE_ABS_DEG]))
    r.number("sigma_out", 0.0, _BIG)
    # A queued fix: t, speed, course, valid; speed and course may be missing.
    r.array(
        "pending", (-1, 4), np.array([_T_ABS_S, 1e4, 1e4, 1.0]), nan_ok=np.array([0, 1, 1, 0], bool)
    )
    r.number("t_fix", -_T_ABS_S, _T_ABS_S, optional=True)
    r.number("t_cog", -_T_ABS_S, _T_ABS_S, optional=True)
    r.number("v_fix", -1e4, 1e4)
    if "cog_fix" in r.state:  # absent from states saved before it was kept
        r.number("cog_fix", -1e4, 1e4, optional=True)
    r.number("a_long", -1e4, 1e4)
    r.count("cog_rejects")
    # absent from states saved before the streak rule and the held courses
    for name in ("t_reject0", "t_cog_seen", "t_cog_rejected"):
        if name in r.state:
            r.number(name, -_T_ABS_S, _T_ABS_S, optional=True)
    if "cog_held" in r.state:
        # A held course: t, speed, course.
        r.array("cog_held", (-1, 3), np.array([_T_ABS_S, 1e4, 1e4]))
    r.number("still_s", 0.0, _BIG)
    if "zupt_held" in r.state:  # absent from states saved before the updates were held
        # A held zero-rate update: t, mean z gyro, its variance, samples.
        r.array("zupt_held", (-1, 4), np.array([_T_ABS_S, _RATE_ABS_DPS, _BIG, _BIG]))
    r.flag("gap")
    r.flag("mag_ok")
    mag = r.sub("mag")
    mag.number("ref_norm", 0.0, 1e3, optional=True)
    mag.number("ref_dip", -90.0, 90.0, optional=True)
    mag.number("ref_age_s", 0.0, _BIG)
    mag.number("err_var_deg2", 0.0, _BIG)
    for name in ("disturbed", "accepted", "gated"):
        mag.count(name)
    cal = r.sub("magcal")
    cal.array("x", (6,), 1e3)
    cal.covariance("P", 6)
    cal.number("t_last", -_T_ABS_S, _T_ABS_S, optional=True)
    cal.count("updates")
    cal.count("rejected")
    counts = r.sub("counts")
    for name in counts.state:
        counts.count(name)
    # Absent from states saved before the mounting was learned (the samples were the car's).
    if "mount_r" in r.state:
        mount = r.array("mount_r", (3, 3), 1.0 + 1e-6)
        if np.abs(mount @ mount.T - np.eye(3)).max() > 1e-6 or np.linalg.det(mount) < 0.0:
            raise r.fail("mount_r", "not a rotation")
    if "mounting" in r.state:
        MountingLearner.check(r.state["mounting"])


def _none_to(value: Any, missing: float) -> float:
    return missing if value is None else float(value)


def _nan_to_none(rows: np.ndarray) -> list[list[float | None]]:
    return [[v if math.isfinite(v) else None for v in row] for row in rows.tolist()]


@dataclass
class KalmanState:
    """A filter's state vector and covariance."""

    x: np.ndarray
    p: np.ndarray


@dataclass
class FusedState:
    """Everything the fused estimator learns and carries from one block to the next.

    Times in seconds on the samples' own clock, angles in degrees, rates in deg/s, speeds in
    m/s. `mag` and `magcal` are the compass monitor's and the hard-iron calibration's own
    state objects (their settings come from the estimator's parameters and context).
    """

    tilt: KalmanState
    heading: KalmanState
    mag: MagMonitor
    magcal: MagCalibrator
    started: bool = False
    t0: float = 0.0  # time origin of the filter-update schedule, s
    j_prev: float = 0.0  # index of the schedule slot of the last sample
    t_prev: float = 0.0  # time of the last sample, s
    g_prev: np.ndarray = field(default_factory=lambda: np.zeros(3))  # its gyro, deg/s
    yaw_int: float = 0.0  # unwrapped integrated gyro heading, deg
    t_step: float = 0.0  # time of the last filter update, s
    yaw_int_step: float = 0.0  # yaw_int at it, deg
    # Samples since the last filter update, columns B.
    buf: list[np.ndarray] = field(default_factory=list)
    # Gyro projection held between filter updates: sin roll, cos roll, cos pitch, tan pitch.
    coef: tuple[float, float, float, float] = (0.0, 1.0, 1.0, 0.0)
    hist: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (t s, yaw_int deg)
    sigma_out: float = 0.0  # reported heading sigma, deg
    pending: list[list[float]] = field(default_factory=list)  # fixes: t, speed, course, valid
    t_fix: float = -math.inf  # time of the last fix used, s
    v_fix: float = 0.0  # its speed, m/s
    cog_fix: float = math.nan  # its course: a repeat of it is a stalled solution, deg
    a_long: float = 0.0  # longitudinal acceleration from the GPS speed, m/s^2
    t_cog: float = -math.inf  # time of the last course taken, s
    cog_rejects: int = 0  # courses rejected in a row
    t_reject0: float = -math.inf  # time of the first of them, s
    t_cog_seen: float = -math.inf  # time of the last course weighed (taken or not), s
    t_cog_rejected: float = -math.inf  # time of the last course rejected, s
    # Courses inside the gate waiting out cog_burst_margin_s: t s, speed m/s, course deg.
    cog_held: list[list[float]] = field(default_factory=list)
    still_s: float = 0.0  # how long the car has stood still, s
    # Heading zero-rate updates waiting out zero_rate_hold_s: t s, mean z gyro deg/s, its
    # variance (deg/s)^2, samples. At most zero_rate_hold_s / update_period_s + 1 of them.
    zupt_held: list[list[float]] = field(default_factory=list)
    gap: bool = False  # a gap in the samples since the last filter update
    mag_ok: bool = False  # the compass was used at the last filter update
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNT_NAMES, 0))
    # The rotation applied to the samples (v_car = mount_r @ v_sensor) and its learning.
    # Replaced, never changed in place: the estimator keeps what it worked out of it (is it
    # the identity, its angle to the learned one) for as long as it is the same object.
    mount_r: np.ndarray = field(default_factory=lambda: np.eye(3))
    learner: MountingLearner = field(default_factory=MountingLearner)

    def buffer(self) -> np.ndarray:
        """The buffered samples as one array (joined once, kept joined)."""
        if not self.buf:
            return np.zeros((0, B.N))
        if len(self.buf) > 1:
            self.buf = [np.concatenate(self.buf)]
        return self.buf[0]

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": STATE_VERSION,
            "started": self.started,
            "t0": self.t0,
            "j_prev": self.j_prev,
            "t_prev": self.t_prev,
            "g_prev": self.g_prev.tolist(),
            "yaw_int": self.yaw_int,
            "tilt_x": self.tilt.x.tolist(),
            "tilt_p": self.tilt.p.tolist(),
            "heading_x": self.heading.x.tolist(),
            "heading_p": self.heading.p.tolist(),
            "buf": _nan_to_none(self.buffer()),
            "coef": list(self.coef),
            "t_step": self.t_step,
            "yaw_int_step": self.yaw_int_step,
            "hist": self.hist.tolist(),
            "sigma_out": self.sigma_out,
            "pending": [list(f) for f in self.pending],
            "t_fix": finite_or_none(self.t_fix),
            "v_fix": self.v_fix,
            "cog_fix": finite_or_none(self.cog_fix),
            "a_long": self.a_long,
            "t_cog": finite_or_none(self.t_cog),
            "cog_rejects": self.cog_rejects,
            "t_reject0": finite_or_none(self.t_reject0),
            "t_cog_seen": finite_or_none(self.t_cog_seen),
            "t_cog_rejected": finite_or_none(self.t_cog_rejected),
            "cog_held": [list(c) for c in self.cog_held],
            "still_s": self.still_s,
            "zupt_held": [list(z) for z in self.zupt_held],
            "gap": self.gap,
            "mag_ok": self.mag_ok,
            "mag": self.mag.get_state(),
            "magcal": self.magcal.get_state(),
            "counts": dict(self.counts),
            "mount_r": self.mount_r.tolist(),
            "mounting": self.learner.to_dict(),
        }

    @classmethod
    def from_dict(
        cls, d: Mapping[str, Any], params: FusedParams, context: EstimatorContext
    ) -> FusedState:
        """A state from to_dict's mapping; InvalidStateError when it fails check_state."""
        check_state(d)
        s = cls.initial(params, context)
        s.started = bool(d["started"])
        s.t0 = float(d["t0"])
        s.j_prev = float(d["j_prev"])
        s.t_prev = float(d["t_prev"])
        s.g_prev = np.array(d["g_prev"], dtype=float)
        s.yaw_int = float(d["yaw_int"])
        s.tilt = KalmanState(np.array(d["tilt_x"], dtype=float), np.array(d["tilt_p"], dtype=float))
        s.heading = KalmanState(
            np.array(d["heading_x"], dtype=float), np.array(d["heading_p"], dtype=float)
        )
        buf = np.array(d["buf"], dtype=float).reshape(-1, B.N)
        s.buf = [buf] if len(buf) else []
        sr, cr, cp, tp = (float(v) for v in d["coef"])
        s.coef = (sr, cr, cp, tp)
        s.t_step = float(d["t_step"])
        s.yaw_int_step = float(d["yaw_int_step"])
        s.hist = np.array(d["hist"], dtype=float).reshape(-1, 2)
        s.sigma_out = float(d["sigma_out"])
        s.pending = [[float(v) for v in f] for f in d["pending"]]
        s.t_fix = _none_to(d["t_fix"], -math.inf)
        s.v_fix = float(d["v_fix"])
        s.cog_fix = _none_to(d.get("cog_fix"), math.nan)
        s.a_long = float(d["a_long"])
        s.t_cog = _none_to(d["t_cog"], -math.inf)
        s.cog_rejects = int(d["cog_rejects"])
        s.t_reject0 = _none_to(d.get("t_reject0"), -math.inf)
        s.t_cog_seen = _none_to(d.get("t_cog_seen"), -math.inf)
        s.t_cog_rejected = _none_to(d.get("t_cog_rejected"), -math.inf)
        s.cog_held = [[float(v) for v in c] for c in d.get("cog_held", [])]
        s.still_s = float(d["still_s"])
        s.zupt_held = [[float(v) for v in z] for z in d.get("zupt_held", [])]
        s.gap = bool(d["gap"])
        s.mag_ok = bool(d["mag_ok"])
        s.mag.set_state(d["mag"])
        s.magcal.set_state(d["magcal"])
        s.counts.update({k: int(v) for k, v in d["counts"].items()})
        if "mount_r" in d:
            s.mount_r = np.array(d["mount_r"], dtype=float)
        if "mounting" in d:
            s.learner.set_state(d["mounting"])
        return s

    @classmethod
    def initial(cls, params: FusedParams, context: EstimatorContext) -> FusedState:
        """The state of an estimator that has seen nothing yet."""
        p = params
        decl_known = context.declination_deg is not None
        tilt_p = np.diag(
            [p.tilt_sigma0_deg**2, p.tilt_sigma0_deg**2] + [p.gyro_bias_sigma0_dps**2] * 2
        )
        mag0 = p.mag_offset_sigma0_deg if decl_known else p.mag_offset_unknown_sigma0_deg
        # The mount (course minus IMU heading) is the mounting's yaw left over: unknown until
        # the mounting is learned, unless it was given.
        given = context.mounting_rpy_deg is not None
        mount_sigma0 = p.mount_sigma0_deg if given else p.mount_unlearned_sigma0_deg
        mount0 = mount_sigma0 if decl_known else 0.0
        heading_x = np.zeros(H.N)
        heading_x[H.LATENCY] = p.gps_latency_s
        heading_p = np.diag(
            [
                p.heading_sigma0_deg**2,
                p.gyro_bias_sigma0_dps**2,
                p.gyro_scale_sigma0**2,
                mag0**2,
                mount0**2,
                p.gps_latency_sigma_s**2,
                p.slip_lever_sigma0_m**2,
            ]
        )
        return cls(
            tilt=KalmanState(np.zeros(T.N), tilt_p),
            heading=KalmanState(heading_x, heading_p),
            mag=MagMonitor(p, context.mag_field_gauss, context.mag_dip_deg),
            magcal=MagCalibrator(
                p, context.declination_deg, context.mag_field_gauss, context.mag_dip_deg
            ),
            sigma_out=p.heading_sigma0_deg,
        )
