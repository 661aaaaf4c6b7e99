"""Method `fused`: our heading estimator (docs/design.md "The estimators").

Two small Kalman filters share one gyro integration:

- tilt filter, states [roll deg, pitch deg, bias_x deg/s, bias_y deg/s], updated from the
  averaged accelerometer after the car's own acceleration (longitudinal from the GPS speed
  derivative, centripetal from speed x yaw rate) is removed, and by zero-rate updates;
- heading filter, states [psi deg (IMU heading, true), bias_z deg/s, z scale-factor error,
  compass offset deg (residual iron / declination), mount deg (course minus IMU heading),
  GPS latency s, antenna slip lever m], updated from the GPS course over ground while moving
  (compared with the heading at the course's time of validity, kinematic side slip
  lever x yaw rate / speed), from the compass and by zero-rate updates at standstill.

The compass goes through an online hard-iron calibration (fused_magcal, learned while GPS
holds the heading), a disturbance check (field norm and dip against the expected or a learned
field) and an innovation gate; its error is judged online from innovation statistics
(fused_magcheck), and its updates are treated as correlated over `mag_corr_time_s`.

Between filter updates (every `update_period_s`, on a schedule fixed by the samples' own
timestamps, so any block partition gives bit-identical results) the gyro is integrated sample
by sample with the tilt coefficients frozen: the per-sample work is a few vectorised numpy
operations and one sequential cumulative sum; the samples are buffered and reduced once per
filter update.

The output heading is the car's: psi + mount, clockwise from true north in [0, 360). With no
declination given, only the compass-minus-course difference is observable; the mount is then
pinned at 0 and the whole difference is learned as the compass offset (minus the declination).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from gyrogate.estimator.angles import wrap180_scalar as wrap180
from gyrogate.estimator.api import EstimatorContext, InvalidStateError
from gyrogate.estimator.fused_kalman import predict, scalar_update
from gyrogate.estimator.fused_magcal import MagCalibrator
from gyrogate.estimator.fused_magcheck import MagMonitor, tilt_compensate
from gyrogate.estimator.fused_params import FusedParams
from gyrogate.estimator.state_check import StateReader
from gyrogate.floats import finite_or_none
from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

G_MPS2 = 9.80665
STATE_VERSION = 1

# Columns of the buffer of samples since the last filter update.
_BT, _BG, _BA, _BM, _BY = 0, 1, 4, 7, 10
_BUF_COLS = 11

_H_PSI, _H_BZ, _H_SZ, _H_MAG, _H_MOUNT, _H_LAT, _H_LEVER = range(7)
_NH = 7
_T_ROLL, _T_PITCH, _T_BX, _T_BY = range(4)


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


def check_state(state: Any) -> None:
    """Raise InvalidStateError unless `state` is a fused state that set_state may restore:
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
    r.array("tilt_x", (4,), _TILT_BOUND)
    r.covariance("tilt_p", 4)
    r.array("heading_x", (_NH,), _HEADING_BOUND)
    r.covariance("heading_p", _NH)
    r.array("buf", (-1, _BUF_COLS), _BUF_BOUND, nan_ok=_BUF_NAN_OK)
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
    r.number("still_s", 0.0, _BIG)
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


def _nan_to_none(rows: np.ndarray) -> list[list[float | None]]:
    return [[finite_or_none(v) for v in row] for row in rows.tolist()]


class FusedEstimator:
    """Kalman heading with gyro biases, GPS course, checked compass and zero-rate updates.

    Parameters: any field of FusedParams as a keyword argument.
    """

    name = "fused"

    def __init__(self, context: EstimatorContext | None = None, **params: Any) -> None:
        self.context = context or EstimatorContext()
        self.params = FusedParams.from_mapping(params)
        p = self.params
        self._decl_known = self.context.declination_deg is not None
        self._decl = float(self.context.declination_deg) if self._decl_known else 0.0
        self._mag = MagMonitor(p, self.context.mag_field_gauss, self.context.mag_dip_deg)
        self._magcal = MagCalibrator(
            p,
            self.context.declination_deg,
            self.context.mag_field_gauss,
            self.context.mag_dip_deg,
        )
        self._started = False
        self._t0 = 0.0
        self._j_prev = 0.0
        self._t_prev = 0.0
        self._g_prev = np.zeros(3)
        self._yaw_int = 0.0
        self._xt = np.zeros(4)
        self._pt = np.diag(
            [p.tilt_sigma0_deg**2, p.tilt_sigma0_deg**2] + [p.gyro_bias_sigma0_dps**2] * 2
        )
        mag0 = p.mag_offset_sigma0_deg if self._decl_known else p.mag_offset_unknown_sigma0_deg
        mount0 = p.mount_sigma0_deg if self._decl_known else 0.0
        self._xh = np.zeros(_NH)
        self._xh[_H_LAT] = p.gps_latency_s
        self._ph = np.diag(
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
        self._q_mount = p.mount_rw_deg_rts**2 if self._decl_known else 0.0
        self._buf: list[np.ndarray] = []
        self._t_step = 0.0
        self._yaw_int_step = 0.0
        self._hist = np.zeros((0, 2))  # (t s, integrated gyro heading deg)
        self._sigma_out = p.heading_sigma0_deg
        self._pending: list[list[float]] = []
        self._t_fix = -math.inf
        self._v_fix = 0.0
        self._cog_fix = math.nan  # the previous fix's course: a repeat of it is a stalled solution
        self._a_long = 0.0
        self._t_cog = -math.inf
        self._cog_rejects = 0
        self._still_s = 0.0
        self.counts = {
            "cog_used": 0,
            "cog_rejected": 0,
            "gps_stale": 0,
            "gps_repeated": 0,
            "zupt": 0,
            "no_fix": 0,
            "gaps": 0,
            "cog_reverse": 0,
            "clock_resets": 0,
        }
        self._gap = False
        self._mag_ok = False
        self._eye_h = np.eye(_NH)
        self._coef = (0.0, 1.0, 1.0, 0.0)
        self._eye4 = np.eye(4)

    # ------------------------------------------------------------------ public interface

    def update(self, imu: ImuSeries, gps: GpsSeries) -> HeadingSeries:
        n = len(imu)
        t = np.asarray(imu.t_s, dtype=float)
        if n == 0:
            z = np.zeros(0)
            return HeadingSeries(z, z, z, z, np.zeros((0, 3)), z)
        g = np.asarray(imu.gyro_dps, dtype=float)
        a = np.asarray(imu.accel_g, dtype=float)
        m = np.asarray(imu.mag_gauss, dtype=float)
        if not np.isfinite(g).all():
            bias = np.array([self._xt[_T_BX], self._xt[_T_BY], self._xh[_H_BZ]])
            g = np.where(np.isfinite(g), g, bias)
        if not self._started:
            self._start(t[0], g[0], a[0])
        elif t[0] < self._t_prev - self.params.max_gap_s:
            self._rebase(float(t[0]))

        period = self.params.update_period_s
        j = np.floor((t - self._t0) / period)
        prev = np.empty(n)
        prev[0] = self._j_prev
        prev[1:] = j[:-1]
        starts = np.flatnonzero(j != prev).tolist()
        self._j_prev = float(j[-1])
        cuts = [*starts, n]
        if not starts or starts[0] != 0:
            cuts = [0, *cuts]

        fix_t = np.asarray(gps.t_s, dtype=float)
        arrival = np.searchsorted(t, fix_t, side="right") - 1
        fi = 0
        nf = len(fix_t)

        heading = np.empty(n)
        roll = np.empty(n)
        pitch = np.empty(n)
        bias = np.empty((n, 3))
        sigma = np.empty(n)
        start_set = set(starts)
        for i0, i1 in itertools.pairwise(cuts):
            if i0 in start_set:
                while fi < nf and arrival[fi] < i0:
                    self._queue_fix(gps, fi)
                    fi += 1
                self._step()
            self._propagate(
                t[i0:i1], g[i0:i1], a[i0:i1], m[i0:i1], heading, roll, pitch, bias, sigma, i0
            )
        while fi < nf:
            self._queue_fix(gps, fi)
            fi += 1
        return HeadingSeries(t.copy(), heading, pitch, roll, bias, sigma)

    def get_state(self) -> dict[str, Any]:
        return {
            "version": STATE_VERSION,
            "started": self._started,
            "t0": self._t0,
            "j_prev": self._j_prev,
            "t_prev": self._t_prev,
            "g_prev": self._g_prev.tolist(),
            "yaw_int": self._yaw_int,
            "tilt_x": self._xt.tolist(),
            "tilt_p": self._pt.tolist(),
            "heading_x": self._xh.tolist(),
            "heading_p": self._ph.tolist(),
            "buf": _nan_to_none(self._buffer()),
            "coef": list(self._coef),
            "t_step": self._t_step,
            "yaw_int_step": self._yaw_int_step,
            "hist": self._hist.tolist(),
            "sigma_out": self._sigma_out,
            "pending": [list(f) for f in self._pending],
            "t_fix": finite_or_none(self._t_fix),
            "v_fix": self._v_fix,
            "cog_fix": finite_or_none(self._cog_fix),
            "a_long": self._a_long,
            "t_cog": finite_or_none(self._t_cog),
            "cog_rejects": self._cog_rejects,
            "still_s": self._still_s,
            "gap": self._gap,
            "mag_ok": self._mag_ok,
            "mag": self._mag.get_state(),
            "magcal": self._magcal.get_state(),
            "counts": dict(self.counts),
            # Readable summaries (ignored by set_state).
            "heading_deg": self.heading_deg,
            "gyro_bias_dps": self.gyro_bias_dps,
            "mount_deg": float(self._xh[_H_MOUNT]),
            "mag_offset_deg": float(self._xh[_H_MAG]),
            "declination_deg": self.declination_deg,
            "gps_latency_s": float(self._xh[_H_LAT]),
            "slip_lever_m": float(self._xh[_H_LEVER]),
            "hard_iron_gauss": self._magcal.hard_iron_gauss.tolist(),
        }

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Restore a state from get_state; InvalidStateError (nothing restored) when it
        does not pass check_state."""
        check_state(state)
        self._started = bool(state["started"])
        self._t0 = float(state["t0"])
        self._j_prev = float(state["j_prev"])
        self._t_prev = float(state["t_prev"])
        self._g_prev = np.array(state["g_prev"], dtype=float)
        self._yaw_int = float(state["yaw_int"])
        self._xt = np.array(state["tilt_x"], dtype=float)
        self._pt = np.array(state["tilt_p"], dtype=float)
        self._xh = np.array(state["heading_x"], dtype=float)
        self._ph = np.array(state["heading_p"], dtype=float)
        buf = np.array(state["buf"], dtype=float).reshape(-1, _BUF_COLS)
        self._buf = [buf] if len(buf) else []
        sr, cr, cp, tp = (float(v) for v in state["coef"])
        self._coef = (sr, cr, cp, tp)
        self._t_step = float(state["t_step"])
        self._yaw_int_step = float(state["yaw_int_step"])
        self._hist = np.array(state["hist"], dtype=float).reshape(-1, 2)
        self._sigma_out = float(state["sigma_out"])
        self._pending = [[float(v) for v in f] for f in state["pending"]]
        self._t_fix = -math.inf if state["t_fix"] is None else float(state["t_fix"])
        self._v_fix = float(state["v_fix"])
        cog_fix = state.get("cog_fix")
        self._cog_fix = math.nan if cog_fix is None else float(cog_fix)
        self._a_long = float(state["a_long"])
        self._t_cog = -math.inf if state["t_cog"] is None else float(state["t_cog"])
        self._cog_rejects = int(state["cog_rejects"])
        self._still_s = float(state["still_s"])
        self._gap = bool(state["gap"])
        self._mag_ok = bool(state["mag_ok"])
        self._mag.set_state(state["mag"])
        self._magcal.set_state(state["magcal"])
        self.counts.update({k: int(v) for k, v in state["counts"].items()})

    # ------------------------------------------------------------------ read-outs

    @property
    def heading_deg(self) -> float:
        return float((self._xh[_H_PSI] + self._xh[_H_MOUNT]) % 360.0)

    @property
    def heading_sigma_deg(self) -> float:
        return self._reported_sigma()

    @property
    def gyro_bias_dps(self) -> list[float]:
        return [float(self._xt[_T_BX]), float(self._xt[_T_BY]), float(self._xh[_H_BZ])]

    @property
    def declination_deg(self) -> float:
        """The declination in use: given, or learned as the compass-versus-course offset."""
        return self._decl if self._decl_known else float(-self._xh[_H_MAG])

    @property
    def mag_ok(self) -> bool:
        """The compass passed the disturbance check and the gate at the last filter update."""
        return self._mag_ok

    @property
    def gps_ok(self) -> bool:
        """A GPS course was used within the GPS timeout."""
        return self._t_prev - self._t_cog <= self.params.gps_timeout_s

    @property
    def mag_sigma_deg(self) -> float:
        """The compass error as judged online against GPS."""
        return self._mag.sigma_deg

    # ------------------------------------------------------------------ internals

    def _reported_sigma(self) -> float:
        """The heading's 1-sigma as reported: the filter's own, plus in quadrature what the
        filter does not model (sigma_floor_deg)."""
        var = max(self._heading_var(), 0.0) + self.params.sigma_floor_deg**2
        return math.sqrt(var)

    def _heading_var(self) -> float:
        ph = self._ph
        return float(ph[0, 0] + ph[4, 4] + 2.0 * ph[0, 4])

    def _start(self, t0: float, g0: np.ndarray, a0: np.ndarray) -> None:
        self._started = True
        self._t0 = float(t0)
        self._t_prev = float(t0)
        self._t_step = float(t0)
        self._j_prev = 0.0
        self._g_prev = np.array(g0, dtype=float)
        if np.isfinite(a0).all() and np.linalg.norm(a0) > 0.5:
            self._xt[_T_ROLL] = math.degrees(math.atan2(-a0[1], -a0[2]))
            self._xt[_T_PITCH] = math.degrees(math.atan2(a0[0], math.hypot(a0[1], a0[2])))
        self._freeze_tilt()

    def _rebase(self, t0: float) -> None:
        """The sample clock went back (a sensor or clock reset): keep what was learned, forget
        what was tied to the old time line, and treat it as a gap."""
        self._t0 = t0
        self._t_prev = t0
        self._t_step = t0
        self._j_prev = 0.0
        self._hist = np.zeros((0, 2))
        self._buf = []
        self._pending = []
        self._t_fix = -math.inf
        self._t_cog = -math.inf
        self._still_s = 0.0
        self._magcal.t_last = -math.inf
        self._gap = True
        self.counts["clock_resets"] += 1

    def _queue_fix(self, gps: GpsSeries, i: int) -> None:
        self._pending.append(
            [
                float(gps.t_s[i]),
                float(gps.speed_mps[i]),
                float(gps.cog_deg[i]),
                1.0 if bool(gps.valid[i]) else 0.0,
            ]
        )

    def _propagate(
        self,
        t: np.ndarray,
        g: np.ndarray,
        a: np.ndarray,
        m: np.ndarray,
        heading: np.ndarray,
        roll: np.ndarray,
        pitch: np.ndarray,
        bias: np.ndarray,
        sigma: np.ndarray,
        i0: int,
    ) -> None:
        n = len(t)
        xt, xh = self._xt, self._xh
        sr, cr, cp, tp = self._coef
        gg = np.empty((n + 1, 3))
        gg[0] = self._g_prev
        gg[1:] = g
        wx = gg[:, 0] - xt[_T_BX]
        wy = gg[:, 1] - xt[_T_BY]
        wz = (gg[:, 2] - xh[_H_BZ]) * (1.0 + xh[_H_SZ])
        c = sr * wy + cr * wz
        rates = np.empty((n + 1, 3))
        rates[:, 0] = wx + tp * c
        rates[:, 1] = cr * wy - sr * wz
        rates[:, 2] = c / cp
        tt = np.empty(n + 1)
        tt[0] = self._t_prev
        tt[1:] = t
        half_dt = tt[1:] - tt[:-1]
        np.maximum(half_dt, 0.0, out=half_dt)
        gap = half_dt > self.params.max_gap_s
        first_after_gap = -1
        sigma_before_gap = self._sigma_out
        if gap.any():
            # Nothing is known about the rotation over a gap in the samples: integrate nothing,
            # and open the heading at once by what the car could have turned in it, so the
            # samples after the gap already say so and the next compass or GPS course is
            # believed rather than gated out.
            self._open_heading_for_gap(float(half_dt[gap].sum()))
            first_after_gap = int(np.flatnonzero(gap)[0])
            half_dt[gap] = 0.0
            self._gap = True
        half_dt *= 0.5
        cum = np.empty((n + 1, 4))
        cum[0] = (xt[_T_ROLL], xt[_T_PITCH], xh[_H_PSI], self._yaw_int)
        cum[1:, :3] = (rates[:-1] + rates[1:]) * half_dt[:, None]
        cum[1:, 3] = cum[1:, 2]
        np.cumsum(cum, axis=0, out=cum)

        i1 = i0 + n
        roll[i0:i1] = cum[1:, 0]
        pitch[i0:i1] = cum[1:, 1]
        heading[i0:i1] = (cum[1:, 2] + xh[_H_MOUNT]) % 360.0
        bias[i0:i1] = (xt[_T_BX], xt[_T_BY], xh[_H_BZ])
        sigma[i0:i1] = self._sigma_out
        if first_after_gap > 0:
            sigma[i0 : i0 + first_after_gap] = sigma_before_gap

        xt[_T_ROLL] = cum[-1, 0]
        xt[_T_PITCH] = cum[-1, 1]
        xh[_H_PSI] = cum[-1, 2]
        self._yaw_int = float(cum[-1, 3])
        self._g_prev = gg[-1].copy()
        self._t_prev = float(t[-1])
        # The raw samples wait for the next filter update, which reduces them in one piece, so
        # its statistics do not depend on how the samples were split into blocks.
        self._buf.append(np.concatenate((t[:, None], g, a, m, cum[1:, 3:4]), axis=1))

    def _open_heading_for_gap(self, gap_s: float) -> None:
        """Add to the heading variance what the car could have turned in gap_s seconds."""
        prm = self.params
        spread_deg = min(prm.gap_yaw_rate_max_dps * gap_s, 180.0)
        var = max(spread_deg * spread_deg / 3.0, prm.gap_heading_sigma_deg**2)
        self._ph[_H_PSI, _H_PSI] += var
        self._sigma_out = self._reported_sigma()

    def _buffer(self) -> np.ndarray:
        if not self._buf:
            return np.zeros((0, _BUF_COLS))
        if len(self._buf) > 1:
            self._buf = [np.concatenate(self._buf)]
        return self._buf[0]

    def _freeze_tilt(self) -> None:
        """Tilt coefficients of the gyro projection, held until the next filter update."""
        r = math.radians(self._xt[_T_ROLL])
        p = math.radians(self._xt[_T_PITCH])
        self._coef = (math.sin(r), math.cos(r), math.cos(p), math.tan(p))

    def _lookup(self, tv: float) -> tuple[float, float, float, float]:
        """IMU heading at time tv, lag now - tv, heading change since, yaw rate at tv (deg/s)."""
        hist = self._hist
        if len(hist) == 0:
            return float(self._xh[_H_PSI]), 0.0, 0.0, 0.0
        tv = min(tv, self._t_prev)
        y = np.interp((tv - 0.25, tv, tv + 0.25), hist[:, 0], hist[:, 1])
        span = min(tv + 0.25, self._t_prev) - max(tv - 0.25, float(hist[0, 0]))
        rate = float(y[2] - y[0]) / span if span > 0 else 0.0
        d = self._yaw_int - float(y[1])
        return float(self._xh[_H_PSI]) - d, self._t_prev - tv, d, rate

    def _step(self) -> None:
        """One filter update from what accumulated since the previous one."""
        prm = self.params
        dt = max(self._t_prev - self._t_step, 0.0)
        turned = self._yaw_int - self._yaw_int_step
        if dt > 0.0:
            self._predict(dt, turned)
        after_gap = self._gap
        if self._gap:
            # The heading was opened when the gap was seen (_open_heading_for_gap).
            self._gap = False
            self._pt[_T_ROLL, _T_ROLL] += prm.tilt_sigma0_deg**2
            self._pt[_T_PITCH, _T_PITCH] += prm.tilt_sigma0_deg**2
            self.counts["gaps"] += 1

        buf = self._buffer()
        self._buf = []
        if len(buf):
            self._hist = np.concatenate((self._hist, buf[:, (_BT, _BY)]))
        if after_gap and len(self._hist) > 1:
            # The IMU heading is unknown inside the gap: the history restarts after it, so a
            # fix whose time of validity falls in the gap is not compared with a heading
            # interpolated across it (its course saw the turn the gyro missed).
            jumps = np.flatnonzero(np.diff(self._hist[:, 0]) > prm.max_gap_s)
            if len(jumps):
                self._hist = self._hist[int(jumps[-1]) + 1 :]
        n = len(buf)
        gm = gvar = am = avar = mm = None
        na = nm = 0
        tm = 0.0
        if n:
            s1 = buf.sum(axis=0)
            s2 = (buf * buf).sum(axis=0)
            gm = s1[_BG : _BG + 3] / n
            gvar = np.maximum(s2[_BG : _BG + 3] / n - gm * gm, 0.0)
            if math.isfinite(float(s1[_BA : _BA + 3].sum())):
                na = n
                am = s1[_BA : _BA + 3] / n
                avar = np.maximum(s2[_BA : _BA + 3] / n - am * am, 0.0)
            else:
                a = buf[np.isfinite(buf[:, _BA : _BA + 3]).all(axis=1), _BA : _BA + 3]
                na = len(a)
                if na:
                    am = a.mean(axis=0)
                    avar = a.var(axis=0)
            if math.isfinite(float(s1[_BM : _BM + 3].sum())):
                nm = n
                mm = s1[_BM : _BM + 3] / n
                tm = float(s1[_BT]) / n
            else:
                rows = buf[np.isfinite(buf[:, _BM : _BM + 3]).all(axis=1)]
                nm = len(rows)
                if nm:
                    mm = rows[:, _BM : _BM + 3].mean(axis=0)
                    tm = float(rows[:, _BT].mean())

        for fix in self._pending:
            self._gps_fix(*fix)
        self._pending = []

        gps_recent = self._t_prev - self._t_fix <= prm.gps_timeout_s
        still = False
        if n >= 2 and am is not None and gm is not None:
            gstd = math.sqrt(float(gvar.sum()))
            astd = math.sqrt(float(avar.sum()))
            imu_still = gstd < prm.still_gyro_std_dps and astd < prm.still_accel_std_g
            if gps_recent:
                still = imu_still and self._v_fix < prm.still_speed_mps
            else:
                b = np.array([self._xt[_T_BX], self._xt[_T_BY], self._xh[_H_BZ]])
                still = imu_still and float(np.linalg.norm(gm - b)) < prm.still_rate_dps
        self._still_s = self._still_s + dt if still else 0.0
        if still and self._still_s >= prm.still_min_s:
            self._zupt(gm, gvar, n)

        if am is not None and gm is not None:
            self._tilt_update(am, gm, still, gps_recent)
        self._mag_ok = False
        if nm > 0 and mm is not None:
            self._mag_update(mm, tm, dt, gps_recent)

        xh = self._xh
        xh[_H_PSI] %= 360.0
        xh[_H_MAG] = wrap180(xh[_H_MAG])
        xh[_H_MOUNT] = wrap180(xh[_H_MOUNT])
        self._freeze_tilt()
        self._sigma_out = self._reported_sigma()
        self._t_step = self._t_prev
        self._yaw_int_step = self._yaw_int
        keep = int(np.searchsorted(self._hist[:, 0], self._t_prev - prm.history_s, side="left"))
        if keep > 0:
            self._hist = self._hist[keep:]

    def _predict(self, dt: float, turned: float) -> None:
        prm = self.params
        arw2 = prm.gyro_arw_deg_rts**2 * dt
        turn2 = (prm.turn_noise_deg_per_deg * turned) ** 2
        phi = self._eye_h.copy()
        phi[_H_PSI, _H_BZ] = -dt
        phi[_H_PSI, _H_SZ] = turned
        qh = np.array(
            [
                arw2 + turn2,
                prm.gyro_bias_rw_dps_rts**2 * dt,
                prm.gyro_scale_rw_rts**2 * dt,
                prm.mag_offset_rw_deg_rts**2 * dt,
                self._q_mount * dt,
                0.0,
                0.0,
            ]
        )
        self._ph = predict(self._ph, phi, qh)
        phi_t = self._eye4.copy()
        phi_t[_T_ROLL, _T_BX] = -dt
        phi_t[_T_PITCH, _T_BY] = -dt
        bq = prm.gyro_bias_rw_dps_rts**2 * dt
        self._pt = predict(self._pt, phi_t, np.array([arw2 + turn2, arw2 + turn2, bq, bq]))

    def _gps_fix(self, t_f: float, v: float, cog: float, valid: float) -> None:
        prm = self.params
        if valid < 0.5 or not math.isfinite(v) or not math.isfinite(t_f):
            self.counts["no_fix"] += 1
            return
        # A moving receiver never reports the same speed and course to the last bit twice: a
        # repeat is a stalled solution stamped anew (the course it carries is old, from before
        # whatever turn the car made since), so it is neither a course nor a speed change.
        if v >= prm.cog_min_speed_mps and v == self._v_fix and cog == self._cog_fix:
            self.counts["gps_repeated"] += 1
            return
        gap = t_f - self._t_fix
        self._a_long = max(-8.0, min(8.0, (v - self._v_fix) / gap)) if 0.0 < gap <= 2.0 else 0.0
        self._t_fix = t_f
        self._v_fix = v
        self._cog_fix = cog
        if v < prm.cog_min_speed_mps or not math.isfinite(cog):
            return
        xh = self._xh
        tv = t_f - xh[_H_LAT]
        # Older than the history (or than a gap in it), or a fix timed inside a gap the IMU has
        # not bridged yet: there is no IMU heading at its time to compare the course with.
        stale = tv < self._t_prev - prm.history_s or (len(self._hist) and tv < self._hist[0, 0])
        if stale or tv > self._t_prev + prm.max_gap_s:
            self.counts["gps_stale"] += 1
            return
        psi_v, lag, d, rate = self._lookup(tv)
        # Kinematic side slip of the antenna ahead of the rear axle: lever x yaw rate / speed.
        slip = xh[_H_LEVER] * rate / v
        innov = wrap180(cog - psi_v - xh[_H_MOUNT] - slip)
        vel = math.degrees(math.atan2(prm.cog_vel_sigma_mps, v))
        r = prm.cog_sigma_deg**2 + vel * vel + (prm.cog_slip_deg_per_dps * rate) ** 2
        if abs(innov) > prm.cog_reverse_deg and self._heading_var() < 30.0**2:
            # Course opposite a well-known heading: the car is reversing, not turned round.
            self.counts["cog_reverse"] += 1
            return
        h = np.array([1.0, lag, -d, 0.0, 1.0, -rate, rate / v])
        ok, _ = scalar_update(xh, self._ph, h, innov, r, prm.cog_gate_sigma)
        xh[_H_LAT] = min(max(xh[_H_LAT], 0.0), prm.gps_latency_max_s)
        xh[_H_LEVER] = min(max(xh[_H_LEVER], -prm.slip_lever_max_m), prm.slip_lever_max_m)
        if ok:
            self.counts["cog_used"] += 1
            self._cog_rejects = 0
            self._t_cog = t_f
        else:
            self.counts["cog_rejected"] += 1
            self._cog_rejects += 1
            lasting = t_f - self._t_cog >= prm.cog_reject_reset_s
            if self._cog_rejects >= prm.cog_reject_reset and lasting:
                # Persistently contradicted by GPS: reopen the heading rather than stay stuck.
                self._ph[_H_PSI, _H_PSI] += innov * innov
                self._cog_rejects = 0

    def _zupt(self, gm: np.ndarray, gvar: np.ndarray, n: float) -> None:
        prm = self.params
        self.counts["zupt"] += 1
        z2 = prm.zupt_sigma_dps**2
        for axis, state in ((0, _T_BX), (1, _T_BY)):
            innov = float(gm[axis] - self._xt[state])
            r = float(gvar[axis]) / n + z2
            scalar_update(self._xt, self._pt, self._eye4[state], innov, r, 8.0)
        innov = float(gm[2] - self._xh[_H_BZ])
        r = float(gvar[2]) / n + z2
        scalar_update(self._xh, self._ph, self._eye_h[_H_BZ], innov, r, 8.0)

    def _tilt_update(self, f: np.ndarray, gm: np.ndarray, still: bool, gps_recent: bool) -> None:
        prm = self.params
        ax = ay = 0.0
        if still:
            car_deg = 0.0
        elif gps_recent:
            v = max(0.0, self._v_fix + self._a_long * (self._t_prev - self._t_fix))
            rz = math.radians((gm[2] - self._xh[_H_BZ]) * (1.0 + self._xh[_H_SZ]))
            along, alat = self._a_long, v * rz
            mount = math.radians(self._xh[_H_MOUNT])
            cm, sm = math.cos(mount), math.sin(mount)
            ax = (along * cm - alat * sm) / G_MPS2
            ay = (along * sm + alat * cm) / G_MPS2
            mag_a = math.hypot(along, alat)
            car = prm.car_accel_sigma_mps2 + prm.car_accel_sigma_frac * mag_a
            car_deg = math.degrees(car / G_MPS2)
        else:
            car_deg = prm.tilt_no_gps_sigma_deg
        dx, dy, dz = ax - f[0], ay - f[1], -f[2]
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if norm < 0.3:
            return
        roll_m = math.degrees(math.atan2(dy, dz))
        pitch_m = math.degrees(math.atan2(-dx, math.hypot(dy, dz)))
        r = prm.tilt_meas_sigma_deg**2 + (prm.tilt_norm_deg_per_g * (norm - 1.0)) ** 2
        r += car_deg * car_deg
        innov = wrap180(roll_m - self._xt[_T_ROLL])
        scalar_update(self._xt, self._pt, self._eye4[_T_ROLL], innov, r, prm.tilt_gate_sigma)
        innov = pitch_m - self._xt[_T_PITCH]
        scalar_update(self._xt, self._pt, self._eye4[_T_PITCH], innov, r, prm.tilt_gate_sigma)

    def _mag_update(self, mm: np.ndarray, tm: float, dt: float, gps_recent: bool) -> None:
        prm = self.params
        roll, pitch = float(self._xt[_T_ROLL]), float(self._xt[_T_PITCH])
        psi_v, lag, d, _ = self._lookup(tm)
        well_known = (
            gps_recent
            and self._t_prev - self._t_cog <= prm.gps_timeout_s
            and self._heading_var() < prm.magcal_heading_sigma_deg**2
        )
        if prm.magcal_enabled and well_known:
            self._magcal.update(tm, mm, psi_v + float(self._xh[_H_MOUNT]), pitch, roll)
        mc = self._magcal.correct(mm) if prm.magcal_enabled else mm
        hdg, norm, dip = tilt_compensate((float(mc[0]), float(mc[1]), float(mc[2])), roll, pitch)
        if norm <= 0.0 or not self._mag.check(norm, dip, dt):
            return
        innov = wrap180(hdg + self._decl - psi_v - self._xh[_H_MAG])
        h = np.array([1.0, lag, -d, 1.0, 0.0, 0.0, 0.0])
        hph = float(h @ self._ph @ h)
        tilt_sigma = math.sqrt(float(self._pt[0, 0] + self._pt[1, 1]))
        tilt_term = math.tan(math.radians(min(abs(dip), 80.0))) * tilt_sigma
        var1 = self._mag.err_var_deg2 + tilt_term * tilt_term
        if (
            gps_recent
            and self._t_prev - self._t_cog <= prm.gps_timeout_s
            and hph < prm.mag_judge_heading_sigma_deg**2
        ):
            self._mag.judge(innov, hph, dt)
        if innov * innov > prm.mag_gate_sigma**2 * (hph + var1):
            self._mag.gated += 1
            return
        inflate = max(1.0, prm.mag_corr_time_s / max(dt, 1e-3))
        scalar_update(self._xh, self._ph, h, innov, var1 * inflate, math.inf)
        self._mag.accepted += 1
        self._mag_ok = True
