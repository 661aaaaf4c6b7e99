"""Method `fused`: our heading estimator (docs/design.md "The estimators").

Two small Kalman filters share one gyro integration:

- the tilt filter (fused_tilt), roll, pitch and the x/y gyro biases, updated from the
  averaged accelerometer after the car's own acceleration (longitudinal from the GPS speed
  derivative, centripetal from speed x yaw rate) is removed, and by zero-rate updates;
- the heading filter (fused_heading), the IMU heading, z bias and scale factor, compass
  offset, mount (course minus IMU heading), GPS latency and antenna slip lever, updated from
  the GPS course over ground while moving (compared with the heading at the course's time of
  validity), from the compass and by zero-rate updates at standstill.

This module decides which measurement each filter gets and when. The compass goes through an
online hard-iron calibration (fused_magcal, learned while GPS holds the heading), a
disturbance check (field norm and dip against the expected or a learned field) and an
innovation gate; its error is judged online from innovation statistics (fused_magcheck), and
its updates are treated as correlated over `mag_corr_time_s`. Everything learned is one
FusedState (fused_state), saved and restored as a whole.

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
from dataclasses import dataclass
from typing import Any

import numpy as np

from gyrogate.estimator.angles import wrap180_scalar as wrap180
from gyrogate.estimator.api import EstimatorContext
from gyrogate.estimator.fused_heading import HeadingFilter
from gyrogate.estimator.fused_magcal import body_from_ned
from gyrogate.estimator.fused_magcheck import tilt_compensate
from gyrogate.estimator.fused_params import FusedParams
from gyrogate.estimator.fused_state import STATE_VERSION, B, FusedState, H, T, check_state
from gyrogate.estimator.fused_tilt import TiltFilter
from gyrogate.estimator.mounting import (
    coarse_rotation,
    rotation_angle_deg,
    rotation_from_rpy,
    rpy_from_rotation,
)
from gyrogate.estimator.tilt import gravity_tilt_deg
from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

__all__ = ["STATE_VERSION", "FusedEstimator", "check_state"]

G_MPS2 = 9.80665
# Half-width of the window over which the yaw rate at a course's time is taken, s.
_RATE_HALF_WINDOW_S = 0.25
# A given mounting this far from the learned one is flagged, deg.
MOUNTING_DISAGREE_DEG = 5.0
# Forward from the acceleration fit is applied once its yaw sigma is below this, deg.
_FORWARD_SIGMA_DEG = 5.0
_IDENTITY = np.eye(3)
# Cap of what relearning after a knock adds to the reported heading sigma, deg.
_RELEARN_SIGMA_MAX_DEG = 10.0


def _is_identity(r: np.ndarray) -> bool:
    """np.array_equal(r, _IDENTITY) for a 3 x 3 rotation, without its argument handling
    (asked at every piece of every block)."""
    return bool((r == _IDENTITY).all())


def _yaw_frame(yaw_deg: float) -> np.ndarray:
    """v_b = _yaw_frame(a) @ v_a for a frame b turned by yaw_deg (clockwise from above) from a."""
    y = math.radians(yaw_deg)
    c, s = math.cos(y), math.sin(y)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class _Reduced:
    """The buffered samples of one filter update, reduced: means and variances per axis of
    gyro (deg/s) and specific force (g), the mean field (gauss) and its mean time (s)."""

    n: int = 0
    gm: np.ndarray | None = None
    gvar: np.ndarray | None = None
    am: np.ndarray | None = None
    avar: np.ndarray | None = None
    mm: np.ndarray | None = None
    tm: float = 0.0


def _reduce(buf: np.ndarray) -> _Reduced:
    out = _Reduced(n=len(buf))
    n = out.n
    if not n:
        return out
    s1 = buf.sum(axis=0)
    s2 = (buf * buf).sum(axis=0)
    gm = s1[B.GYRO : B.GYRO + 3] / n
    out.gm = gm
    out.gvar = np.maximum(s2[B.GYRO : B.GYRO + 3] / n - gm * gm, 0.0)
    if math.isfinite(float(s1[B.ACCEL : B.ACCEL + 3].sum())):
        am = s1[B.ACCEL : B.ACCEL + 3] / n
        out.am = am
        out.avar = np.maximum(s2[B.ACCEL : B.ACCEL + 3] / n - am * am, 0.0)
    else:
        a = buf[np.isfinite(buf[:, B.ACCEL : B.ACCEL + 3]).all(axis=1), B.ACCEL : B.ACCEL + 3]
        if len(a):
            out.am = a.mean(axis=0)
            out.avar = a.var(axis=0)
    if math.isfinite(float(s1[B.MAG : B.MAG + 3].sum())):
        out.mm = s1[B.MAG : B.MAG + 3] / n
        out.tm = float(s1[B.T]) / n
    else:
        rows = buf[np.isfinite(buf[:, B.MAG : B.MAG + 3]).all(axis=1)]
        if len(rows):
            out.mm = rows[:, B.MAG : B.MAG + 3].mean(axis=0)
            out.tm = float(rows[:, B.T].mean())
    return out


class FusedEstimator:
    """Kalman heading with gyro biases, GPS course, checked compass and zero-rate updates.

    Parameters: any field of FusedParams as a keyword argument.
    """

    name = "fused"

    def __init__(self, context: EstimatorContext | None = None, **params: Any) -> None:
        self.context = context or EstimatorContext()
        self.params = FusedParams.from_mapping(params)
        self._decl_known = self.context.declination_deg is not None
        self._decl = float(self.context.declination_deg or 0.0) if self._decl_known else 0.0
        given = self.context.mounting_rpy_deg
        self._given = None if given is None else rotation_from_rpy(*given)
        self._fixes_for_learner: list[tuple[float, float]] = []
        self._angle_kept: tuple[np.ndarray, bytes, float] | None = None
        self._identity_kept: tuple[np.ndarray, bool] | None = None
        self._bind(FusedState.initial(self.params, self.context))
        if self._given is not None:
            self.state.mount_r = self._given.copy()

    def _bind(self, state: FusedState) -> None:
        self.state = state
        self.tilt = TiltFilter(self.params, state.tilt)
        self.heading = HeadingFilter(self.params, state.heading, self._decl_known)

    @property
    def counts(self) -> dict[str, int]:
        counts: dict[str, int] = self.state.counts
        return counts

    # ------------------------------------------------------------------ public interface

    def update(self, imu: ImuSeries, gps: GpsSeries) -> HeadingSeries:
        s = self.state
        n = len(imu)
        t = np.asarray(imu.t_s, dtype=float)
        if n == 0:
            z = np.zeros(0)
            return HeadingSeries(z, z, z, z, np.zeros((0, 3)), z)
        g = np.asarray(imu.gyro_dps, dtype=float)
        a = np.asarray(imu.accel_g, dtype=float)
        m = np.asarray(imu.mag_gauss, dtype=float)
        if not s.started and self._given is None and np.isfinite(a[0]).all() and np.any(a[0]):
            s.mount_r = coarse_rotation(a[0])
        if not s.started:
            g0, a0, _ = self._car_axes(g[:1], a[:1], m[:1])
            self._start(t[0], g0[0], a0[0])
        elif t[0] < s.t_prev - self.params.max_gap_s:
            self._rebase(float(t[0]))

        period = self.params.update_period_s
        j = np.floor((t - s.t0) / period)
        prev = np.empty(n)
        prev[0] = s.j_prev
        prev[1:] = j[:-1]
        starts = np.flatnonzero(j != prev).tolist()
        s.j_prev = float(j[-1])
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
            # The rotation may change at a filter update: each piece in the axes of its time.
            gc, ac, mc = self._car_axes(g[i0:i1], a[i0:i1], m[i0:i1])
            self._propagate(t[i0:i1], gc, ac, mc, heading, roll, pitch, bias, sigma, i0)
        while fi < nf:
            self._queue_fix(gps, fi)
            fi += 1
        return HeadingSeries(t.copy(), heading, pitch, roll, bias, sigma)

    def get_state(self) -> dict[str, Any]:
        xh = self.state.heading.x
        return {
            **self.state.to_dict(),
            # Readable summaries (ignored by set_state).
            "heading_deg": self.heading_deg,
            "gyro_bias_dps": self.gyro_bias_dps,
            "mount_deg": float(xh[H.MOUNT]),
            "mag_offset_deg": float(xh[H.MAG_OFFSET]),
            "declination_deg": self.declination_deg,
            "gps_latency_s": float(xh[H.LATENCY]),
            "slip_lever_m": float(xh[H.LEVER]),
            "hard_iron_gauss": self.state.magcal.hard_iron_gauss.tolist(),
        }

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Restore a state from get_state; InvalidStateError (nothing restored) when it
        does not pass check_state."""
        self._bind(FusedState.from_dict(state, self.params, self.context))

    # ------------------------------------------------------------------ read-outs

    @property
    def heading_deg(self) -> float:
        return float(self.heading.heading_deg)

    @property
    def heading_sigma_deg(self) -> float:
        return self._reported_sigma()

    @property
    def gyro_bias_dps(self) -> list[float]:
        """The gyro biases in the axes of the samples (the sensor's)."""
        return [float(v) for v in self.state.mount_r.T @ self._bias()]

    @property
    def declination_deg(self) -> float:
        """The declination in use: given, or learned as the compass-versus-course offset."""
        return self._decl if self._decl_known else float(-self.state.heading.x[H.MAG_OFFSET])

    @property
    def mag_ok(self) -> bool:
        """The compass passed the disturbance check and the gate at the last filter update."""
        return bool(self.state.mag_ok)

    @property
    def gps_ok(self) -> bool:
        """A GPS course was used within the GPS timeout (plus the time a course is held:
        cog_burst_margin_s), so that one course dropped at 1 Hz is not "GPS lost"."""
        prm = self.params
        age_s = self.state.t_prev - self.state.t_cog
        return bool(age_s <= prm.gps_timeout_s + prm.cog_burst_margin_s)

    @property
    def mag_sigma_deg(self) -> float:
        """The compass error as judged online against GPS."""
        return float(self.state.mag.sigma_deg)

    # ------------------------------------------------------------------ internals

    def _car_axes(
        self, g: np.ndarray, a: np.ndarray, m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Samples in the car's axes, as the filters take them (v_car = mount_r @ v); a gyro
        sample that is not finite is taken as the bias alone."""
        r = self.state.mount_r
        identity = self._mount_is_identity()
        if not np.isfinite(g).all():
            b = self._bias() if identity else r.T @ self._bias()
            g = np.where(np.isfinite(g), g, b)
        if identity:
            return g, a, m
        return g @ r.T, a @ r.T, m @ r.T

    def _mount_is_identity(self) -> bool:
        """_is_identity(mount_r), kept for the same mount_r (replaced, never changed in
        place): asked twice at every piece of every block."""
        mount_r = self.state.mount_r
        kept = self._identity_kept
        if kept is None or kept[0] is not mount_r:
            kept = self._identity_kept = (mount_r, _is_identity(mount_r))
        return kept[1]

    def _bias(self) -> np.ndarray:
        xt, xh = self.state.tilt.x, self.state.heading.x
        return np.array([xt[T.BIAS_X], xt[T.BIAS_Y], xh[H.BIAS_Z]])

    def _reported_sigma(self) -> float:
        """The heading's 1-sigma as reported: the filter's own, plus in quadrature what the
        filter does not model (sigma_floor_deg)."""
        var = max(self.heading.output_var(), 0.0) + self.params.sigma_floor_deg**2
        learner = self.state.learner
        if self._given is None and learner.changes and not learner.learned:
            # Relearning after a knock: the axes the filters work in are still settling, by
            # up to what the learner is unsure of (the filters' own covariance misses it).
            unsure = min(max(learner.sigmas_deg()), _RELEARN_SIGMA_MAX_DEG)
            var += unsure * unsure
        return math.sqrt(var)

    def _start(self, t0: float, g0: np.ndarray, a0: np.ndarray) -> None:
        s = self.state
        s.started = True
        s.t0 = float(t0)
        s.t_prev = float(t0)
        s.t_step = float(t0)
        s.j_prev = 0.0
        s.g_prev = np.array(g0, dtype=float)
        self.tilt.start(a0)
        s.coef = self.tilt.coefficients()

    def _rebase(self, t0: float) -> None:
        """The sample clock went back (a sensor or clock reset): keep what was learned, forget
        what was tied to the old time line, and treat it as a gap."""
        s = self.state
        s.t0 = t0
        s.t_prev = t0
        s.t_step = t0
        s.j_prev = 0.0
        s.hist = np.zeros((0, 2))
        s.buf = []
        s.pending = []
        s.t_fix = -math.inf
        s.t_cog = -math.inf
        s.t_cog_seen = -math.inf
        s.t_reject0 = -math.inf
        s.t_cog_rejected = -math.inf
        s.cog_held = []
        s.still_s = 0.0
        s.zupt_held = []
        s.magcal.t_last = -math.inf
        s.gap = True
        s.counts["clock_resets"] += 1

    def _queue_fix(self, gps: GpsSeries, i: int) -> None:
        self.state.pending.append(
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
        s = self.state
        n = len(t)
        xt, xh = s.tilt.x, s.heading.x
        sr, cr, cp, tp = s.coef
        gg = np.empty((n + 1, 3))
        gg[0] = s.g_prev
        gg[1:] = g
        wx = gg[:, 0] - xt[T.BIAS_X]
        wy = gg[:, 1] - xt[T.BIAS_Y]
        wz = (gg[:, 2] - xh[H.BIAS_Z]) * (1.0 + xh[H.SCALE_Z])
        c = sr * wy + cr * wz
        rates = np.empty((n + 1, 3))
        rates[:, 0] = wx + tp * c
        rates[:, 1] = cr * wy - sr * wz
        rates[:, 2] = c / cp
        tt = np.empty(n + 1)
        tt[0] = s.t_prev
        tt[1:] = t
        half_dt = tt[1:] - tt[:-1]
        np.maximum(half_dt, 0.0, out=half_dt)
        gap = half_dt > self.params.max_gap_s
        first_after_gap = -1
        sigma_before_gap = s.sigma_out
        if gap.any():
            # Nothing is known about the rotation over a gap in the samples: integrate nothing,
            # and open the heading at once by what the car could have turned in it, so the
            # samples after the gap already say so and the next compass or GPS course is
            # believed rather than gated out.
            self._open_heading_for_gap(float(half_dt[gap].sum()))
            first_after_gap = int(np.flatnonzero(gap)[0])
            half_dt[gap] = 0.0
            s.gap = True
        half_dt *= 0.5
        cum = np.empty((n + 1, 4))
        cum[0] = (xt[T.ROLL], xt[T.PITCH], xh[H.PSI], s.yaw_int)
        cum[1:, :3] = (rates[:-1] + rates[1:]) * half_dt[:, None]
        cum[1:, 3] = cum[1:, 2]
        cum.cumsum(axis=0, out=cum)  # np.cumsum's own call, without its dispatch

        i1 = i0 + n
        roll[i0:i1] = cum[1:, 0]
        pitch[i0:i1] = cum[1:, 1]
        heading[i0:i1] = (cum[1:, 2] + xh[H.MOUNT]) % 360.0
        b = (xt[T.BIAS_X], xt[T.BIAS_Y], xh[H.BIAS_Z])
        if not self._mount_is_identity():
            b = tuple(s.mount_r.T @ np.array(b))  # a property of the sensor: in its axes
        bias[i0:i1] = b
        sigma[i0:i1] = s.sigma_out
        if first_after_gap > 0:
            sigma[i0 : i0 + first_after_gap] = sigma_before_gap

        xt[T.ROLL] = cum[-1, 0]
        xt[T.PITCH] = cum[-1, 1]
        xh[H.PSI] = cum[-1, 2]
        s.yaw_int = float(cum[-1, 3])
        s.g_prev = gg[-1].copy()
        s.t_prev = float(t[-1])
        # The raw samples wait for the next filter update, which reduces them in one piece, so
        # its statistics do not depend on how the samples were split into blocks.
        s.buf.append(np.concatenate((t[:, None], g, a, m, cum[1:, 3:4]), axis=1))

    def _open_heading_for_gap(self, gap_s: float) -> None:
        """Add to the heading variance what the car could have turned in gap_s seconds."""
        prm = self.params
        spread_deg = min(prm.gap_yaw_rate_max_dps * gap_s, 180.0)
        var = max(spread_deg * spread_deg / 3.0, prm.gap_heading_sigma_deg**2)
        self.heading.open(var)
        self.state.sigma_out = self._reported_sigma()

    def _lookup(self, tv: float) -> tuple[float, float, float, float]:
        """IMU heading at time tv, lag now - tv, heading change since, yaw rate at tv (deg/s)."""
        s = self.state
        hist = s.hist
        psi = float(s.heading.x[H.PSI])
        if len(hist) == 0:
            return psi, 0.0, 0.0, 0.0
        tv = min(tv, s.t_prev)
        w = _RATE_HALF_WINDOW_S
        y = np.interp((tv - w, tv, tv + w), hist[:, 0], hist[:, 1])
        span = min(tv + w, s.t_prev) - max(tv - w, float(hist[0, 0]))
        rate = float(y[2] - y[0]) / span if span > 0 else 0.0
        d = s.yaw_int - float(y[1])
        return psi - d, s.t_prev - tv, d, rate

    def _step(self) -> None:
        """One filter update from what accumulated since the previous one."""
        prm = self.params
        s = self.state
        dt = max(s.t_prev - s.t_step, 0.0)
        turned = s.yaw_int - s.yaw_int_step
        if dt > 0.0:
            self._predict(dt, turned)
        after_gap = s.gap
        if s.gap:
            # The heading was opened when the gap was seen (_open_heading_for_gap).
            s.gap = False
            self.tilt.open_after_gap()
            s.counts["gaps"] += 1

        buf = s.buffer()
        s.buf = []
        if len(buf):
            s.hist = np.concatenate((s.hist, buf[:, (B.T, B.YAW)]))
        if after_gap and len(s.hist) > 1:
            # The IMU heading is unknown inside the gap: the history restarts after it, so a
            # fix whose time of validity falls in the gap is not compared with a heading
            # interpolated across it (its course saw the turn the gyro missed).
            jumps = np.flatnonzero(np.diff(s.hist[:, 0]) > prm.max_gap_s)
            if len(jumps):
                s.hist = s.hist[int(jumps[-1]) + 1 :]
        red = _reduce(buf)

        for fix in s.pending:
            # The held courses older than the fix by the margin first: courses in time order.
            self._release_courses(fix[0], strictly=True)
            self._gps_fix(*fix)
        s.pending = []
        self._release_courses(s.t_prev)

        gps_recent = s.t_prev - s.t_fix <= prm.gps_timeout_s
        still = False
        if red.n >= 2 and red.am is not None and red.gm is not None:
            assert red.gvar is not None and red.avar is not None
            gstd = math.sqrt(float(red.gvar.sum()))
            astd = math.sqrt(float(red.avar.sum()))
            imu_still = gstd < prm.still_gyro_std_dps and astd < prm.still_accel_std_g
            if gps_recent:
                still = imu_still and s.v_fix < prm.still_speed_mps
            else:
                still = imu_still and float(np.linalg.norm(red.gm - self._bias())) < (
                    prm.still_rate_dps
                )
        s.still_s = s.still_s + dt if still else 0.0
        if still and s.still_s >= prm.still_min_s:
            assert red.gm is not None and red.gvar is not None
            s.counts["zupt"] += 1
            self.tilt.zupt(red.gm, red.gvar, red.n)
            self._hold_zero_rate(float(red.gm[2]), float(red.gvar[2]), red.n)
        elif s.zupt_held:
            # The standstill ended within the hold: the held updates may have seen the car
            # pulling away (see zero_rate_hold_s).
            s.counts["zupt_dropped"] += len(s.zupt_held)
            s.zupt_held = []

        if red.am is not None and red.gm is not None:
            self._tilt_update(red.am, red.gm, still, gps_recent)
        s.mag_ok = False
        if red.mm is not None:
            self._mag_update(red.mm, red.tm, dt, gps_recent)

        if red.am is not None and red.gm is not None:
            self._learn_mounting(red.am, red.gm, dt, still, gps_recent)
        self._fixes_for_learner = []
        self.heading.wrap()
        s.coef = self.tilt.coefficients()
        s.sigma_out = self._reported_sigma()
        s.t_step = s.t_prev
        s.yaw_int_step = s.yaw_int
        keep = int(np.searchsorted(s.hist[:, 0], s.t_prev - prm.history_s, side="left"))
        if keep > 0:
            s.hist = s.hist[keep:]

    def _hold_zero_rate(self, gz_mean_dps: float, gz_var_dps2: float, n: int) -> None:
        """Queue this filter update's heading zero-rate update and apply those held for
        zero_rate_hold_s: a standstill that lasted that long after them was one."""
        s = self.state
        s.zupt_held.append([s.t_prev, gz_mean_dps, gz_var_dps2, float(n)])
        # The slack keeps a schedule's rounding from holding an update one period longer.
        ripe = s.t_prev - self.params.zero_rate_hold_s + 1e-6
        while s.zupt_held and s.zupt_held[0][0] <= ripe:
            _, gm, gv, k = s.zupt_held.pop(0)
            self.heading.zupt(gm, gv, k)

    def _predict(self, dt: float, turned: float) -> None:
        prm = self.params
        arw2 = prm.gyro_arw_deg_rts**2 * dt
        turn2 = (prm.turn_noise_deg_per_deg * turned) ** 2
        self.heading.predict(dt, turned, arw2 + turn2)
        self.tilt.predict(dt, arw2 + turn2)

    def _gps_fix(self, t_f: float, v: float, cog: float, valid: float) -> None:
        prm = self.params
        s = self.state
        if valid < 0.5 or not math.isfinite(v) or not math.isfinite(t_f):
            s.counts["no_fix"] += 1
            return
        # A moving receiver never reports the same speed and course to the last bit twice: a
        # repeat is a stalled solution stamped anew (the course it carries is old, from before
        # whatever turn the car made since), so it is neither a course nor a speed change.
        if v >= prm.cog_min_speed_mps and v == s.v_fix and cog == s.cog_fix:
            s.counts["gps_repeated"] += 1
            return
        self._fixes_for_learner.append((t_f, v))
        gap = t_f - s.t_fix
        s.a_long = max(-8.0, min(8.0, (v - s.v_fix) / gap)) if 0.0 < gap <= 2.0 else 0.0
        s.t_fix = t_f
        s.v_fix = v
        s.cog_fix = cog
        if v < prm.cog_min_speed_mps or not math.isfinite(cog):
            return
        # A heading already open wider than cog_hold_max_sigma_deg (a cold start, a gap in
        # the samples) takes its course at once: what a burst's flank could pull it by is
        # small beside what it does not know.
        held = (
            prm.cog_burst_margin_s > 0.0
            and self.heading.output_var() < prm.cog_hold_max_sigma_deg**2
        )
        self._course(t_f, v, cog, held=held)

    def _release_courses(self, now_s: float, strictly: bool = False) -> None:
        """The held courses that no rejected course followed within cog_burst_margin_s of
        them, by now_s. strictly: only those older than that, before a fix is weighed (a
        rejection exactly the margin after a course still drops it)."""
        s = self.state
        ripe = now_s - self.params.cog_burst_margin_s
        while s.cog_held and (s.cog_held[0][0] < ripe if strictly else s.cog_held[0][0] <= ripe):
            t_f, v, cog = s.cog_held.pop(0)
            self._course(t_f, v, cog, held=False)

    def _course(self, t_f: float, v: float, cog: float, held: bool) -> None:
        """One GPS course against the heading at its time of validity. held: a course inside
        the gate is queued (_release_courses), not taken yet."""
        prm = self.params
        s = self.state
        xh = s.heading.x
        tv = t_f - xh[H.LATENCY]
        # Older than the history (or than a gap in it), or a fix timed inside a gap the IMU has
        # not bridged yet: there is no IMU heading at its time to compare the course with.
        stale = tv < s.t_prev - prm.history_s or (len(s.hist) and tv < s.hist[0, 0])
        if stale or tv > s.t_prev + prm.max_gap_s:
            s.counts["gps_stale"] += 1
            return
        psi_v, lag, d, rate = self._lookup(tv)
        slip = self.heading.slip_deg(rate, v)
        innov = wrap180(cog - psi_v - xh[H.MOUNT] - slip)
        vel = math.degrees(math.atan2(prm.cog_vel_sigma_mps, v))
        r = prm.cog_sigma_deg**2 + vel * vel + (prm.cog_slip_deg_per_dps * rate) ** 2
        if abs(innov) > prm.cog_reverse_deg and self.heading.output_var() < 30.0**2:
            # Course opposite a well-known heading: the car is reversing, not turned round.
            s.counts["cog_reverse"] += 1
            return
        if held and self.heading.course_update(innov, lag, d, rate, v, r, dry_run=True):
            if t_f - s.t_cog_rejected <= prm.cog_burst_margin_s:
                # Just after a rejected course: the falling flank of a burst.
                s.counts["cog_near_rejected"] += 1
            else:
                s.cog_held.append([t_f, v, cog])
            return
        # A streak of rejections is one only while courses keep coming: a stop (or a dark
        # window) between two rejections starts a new one, so rejections before a stop and
        # the first biased courses of pulling away do not add up to a contradiction.
        unbroken = t_f - s.t_cog_seen <= prm.cog_reject_gap_s
        s.t_cog_seen = max(s.t_cog_seen, t_f)
        if not held and self.heading.course_update(innov, lag, d, rate, v, r):
            s.counts["cog_used"] += 1
            s.cog_rejects = 0
            s.t_cog = max(s.t_cog, t_f)
        else:
            s.counts["cog_rejected"] += 1
            if prm.cog_burst_margin_s > 0.0:
                # The peak of a burst: its rising flank, held, goes with it. (What was held
                # before that was released ahead of this fix: a course held is always newer
                # than the rejections before it, and none is left for a reopening below.)
                self._drop_held_after(t_f - prm.cog_burst_margin_s)
                s.t_cog_rejected = max(s.t_cog_rejected, t_f)
            if s.cog_rejects == 0 or not unbroken:
                # No course taken since the start (or a clock reset): nothing confirms the
                # heading, and cog_reject_reset rejections in a row reopen it at once.
                s.t_reject0 = t_f if math.isfinite(s.t_cog) else -math.inf
                s.cog_rejects = 0
            s.cog_rejects += 1
            lasting = t_f - s.t_reject0 >= prm.cog_reject_reset_s
            if s.cog_rejects >= prm.cog_reject_reset and lasting:
                # Persistently contradicted by GPS: reopen the heading rather than stay stuck.
                self.heading.open(innov * innov)
                s.cog_rejects = 0

    def _drop_held_after(self, t_s: float) -> None:
        """Drop the held courses of t_s and later (counted as cog_near_rejected)."""
        s = self.state
        kept = [c for c in s.cog_held if c[0] < t_s]
        s.counts["cog_near_rejected"] += len(s.cog_held) - len(kept)
        s.cog_held = kept

    # ------------------------------------------------------------------ mounting

    def _learn_mounting(
        self, am: np.ndarray, gm: np.ndarray, dt: float, still: bool, gps_recent: bool
    ) -> None:
        """Feed the learner this update's means in sensor axes, then, unless the mounting was
        given, let the samples' rotation follow what it learned."""
        s = self.state
        back = s.mount_r.T  # car axes -> sensor axes
        a_long = s.a_long if gps_recent else None
        changed = s.learner.observe(
            s.t_prev, dt, back @ am, back @ (gm - self._bias()), still, a_long
        )
        latency = float(s.heading.x[H.LATENCY])
        for t_f, v in self._fixes_for_learner:
            changed = s.learner.fix(t_f, v, latency) or changed
        if self._given is not None:
            return
        if changed:
            s.counts["mount_changes"] += 1
        learner = s.learner
        fwd_ok = learner.sigmas_deg()[2] < _FORWARD_SIGMA_DEG
        r_new = learner.rotation(previous=s.mount_r, use_forward=fwd_ok)
        if r_new is None:
            return
        if changed or self._angle_to_mount_deg(r_new) > self.params.mount_reframe_deg:
            self._reframe(r_new, changed)

    def _angle_to_mount_deg(self, r: np.ndarray) -> float:
        """rotation_angle_deg(r, mount_r), kept for the same r and the same mount_r (which is
        replaced, never changed in place): while neither the learner's sums nor the samples'
        rotation change, each filter update asks for the same angle."""
        mount_r = self.state.mount_r
        key = r.tobytes()
        kept = self._angle_kept
        if kept is not None and kept[0] is mount_r and kept[1] == key:
            return kept[2]
        angle = rotation_angle_deg(r, mount_r)
        self._angle_kept = (mount_r, key, angle)
        return angle

    def _reframe(self, r_new: np.ndarray, changed: bool) -> None:
        """Rotate the samples by r_new from now on, and carry the filters into the new axes:
        attitude and biases rotated, the output heading kept where it is."""
        s = self.state
        prm = self.params
        d_r = r_new @ s.mount_r.T  # v_new = d_r @ v_old
        xt, xh = s.tilt.x, s.heading.x
        c_nb = body_from_ned(float(xh[H.PSI]), float(xt[T.PITCH]), float(xt[T.ROLL])).T
        roll, pitch, psi = rpy_from_rotation(c_nb @ d_r.T)
        delta = wrap180(psi - float(xh[H.PSI]))
        recent = s.learner.recent_f
        if changed and recent is not None:
            # Knocked loose: the old axes' attitude says nothing of the new ones; the recent
            # gravity does (the tilt filter gated it out since the knock).
            roll, pitch = gravity_tilt_deg(*(r_new @ recent))
        xt[T.ROLL], xt[T.PITCH] = roll, pitch
        xh[H.PSI] += delta
        if self._decl_known:
            xh[H.MOUNT] -= delta  # the car's heading, psi + mount, stays
        else:
            xh[H.PSI] -= delta  # psi is the car's (it follows the course): the compass moved
            xh[H.MAG_OFFSET] += delta
        b = d_r @ self._bias()
        xt[T.BIAS_X], xt[T.BIAS_Y], xh[H.BIAS_Z] = b
        if changed:
            # Knocked loose: the tilt is only what the recent gravity says, the yaw unknown.
            s.tilt.p[T.ROLL, T.ROLL] += prm.tilt_sigma0_deg**2
            s.tilt.p[T.PITCH, T.PITCH] += prm.tilt_sigma0_deg**2
            if self._decl_known:
                s.heading.p[H.MOUNT, H.MOUNT] += prm.mount_unlearned_sigma0_deg**2
        # The hard iron sits with the sensor: learned in the old axes, it turns with them.
        s.magcal.x[3:] = d_r @ s.magcal.x[3:]
        buf = s.buffer()
        for col in (B.GYRO, B.ACCEL, B.MAG):
            buf[:, col : col + 3] = buf[:, col : col + 3] @ d_r.T
        s.g_prev = d_r @ s.g_prev
        s.mount_r = r_new
        s.counts["mount_reframes"] += 1

    def mounting_status(self) -> dict[str, Any]:
        """How the IMU sits in the car (ZYX roll, pitch, yaw of the sensor's axes in the car's,
        deg), its 1-sigma (the largest of the three, and each), whether it is learned, how
        often it was found changed; with a given mounting, the given angles and whether the
        learned one disagrees with them by more than MOUNTING_DISAGREE_DEG."""
        s = self.state
        learner = s.learner
        sig = list(learner.sigmas_deg())
        if self._given is None:
            learned_r = learner.rotation(
                previous=s.mount_r, use_forward=sig[2] < _FORWARD_SIGMA_DEG
            )
            r = s.mount_r if learned_r is None else learned_r
            mount_var = float(s.heading.p[H.MOUNT, H.MOUNT])
            if self._decl_known and mount_var < sig[2] ** 2:
                # The course has refined the yaw beyond the acceleration's fit.
                r = _yaw_frame(float(s.heading.x[H.MOUNT])) @ r
                sig[2] = math.sqrt(mount_var)
        else:
            learned_r = learner.rotation(previous=self._given, use_forward=True)
            r = self._given if learned_r is None else learned_r
        roll, pitch, yaw = rpy_from_rotation(r)
        out: dict[str, Any] = {
            "roll_deg": roll,
            "pitch_deg": pitch,
            "yaw_deg": yaw,
            "sigma_deg": max(sig),
            "sigma_rpy_deg": sig,
            "learned": learner.learned,
            "changes": learner.changes,
            "given": self._given is not None,
        }
        if self._given is not None:
            given = self.context.mounting_rpy_deg
            assert given is not None
            off = rotation_angle_deg(r, self._given) if learner.learned else None
            out["given_rpy_deg"] = list(given)
            out["disagree_deg"] = off
            out["disagrees"] = off is not None and off > MOUNTING_DISAGREE_DEG
        return out

    def _car_acceleration(self, gm: np.ndarray) -> tuple[tuple[float, float], float]:
        """The car's own horizontal acceleration in sensor x, y (g), from the GPS speed's
        derivative and speed x yaw rate, and the tilt error its uncertainty leaves (deg)."""
        prm = self.params
        s = self.state
        xh = s.heading.x
        v = max(0.0, s.v_fix + s.a_long * (s.t_prev - s.t_fix))
        rz = math.radians((gm[2] - xh[H.BIAS_Z]) * (1.0 + xh[H.SCALE_Z]))
        along, alat = s.a_long, v * rz
        mount = math.radians(xh[H.MOUNT])
        cm, sm = math.cos(mount), math.sin(mount)
        ax = (along * cm - alat * sm) / G_MPS2
        ay = (along * sm + alat * cm) / G_MPS2
        mag_a = math.hypot(along, alat)
        car = prm.car_accel_sigma_mps2 + prm.car_accel_sigma_frac * mag_a
        return (ax, ay), math.degrees(car / G_MPS2)

    def _tilt_update(self, f: np.ndarray, gm: np.ndarray, still: bool, gps_recent: bool) -> None:
        car_g = (0.0, 0.0)
        if still:
            car_deg = 0.0
        elif gps_recent:
            car_g, car_deg = self._car_acceleration(gm)
        else:
            car_deg = self.params.tilt_no_gps_sigma_deg
        self.tilt.update(f, car_g, car_deg)

    def _mag_update(self, mm: np.ndarray, tm: float, dt: float, gps_recent: bool) -> None:
        prm = self.params
        s = self.state
        xh = s.heading.x
        roll, pitch = self.tilt.roll_deg, self.tilt.pitch_deg
        psi_v, lag, d, _ = self._lookup(tm)
        heading_var = self.heading.output_var()
        course_recent = gps_recent and s.t_prev - s.t_cog <= prm.gps_timeout_s
        if prm.magcal_enabled and course_recent and heading_var < prm.magcal_heading_sigma_deg**2:
            s.magcal.update(tm, mm, psi_v + float(xh[H.MOUNT]), pitch, roll)
        mc = s.magcal.correct(mm) if prm.magcal_enabled else mm
        hdg, norm, dip = tilt_compensate((float(mc[0]), float(mc[1]), float(mc[2])), roll, pitch)
        if norm <= 0.0 or not s.mag.check(norm, dip, dt):
            return
        innov = wrap180(hdg + self._decl - psi_v - xh[H.MAG_OFFSET])
        h = self.heading.compass_row(lag, d)
        hph = self.heading.predicted_var(h)
        tilt_term = math.tan(math.radians(min(abs(dip), 80.0))) * self.tilt.sigma_deg
        var1 = s.mag.err_var_deg2 + tilt_term * tilt_term + s.mag.norm_var_deg2(norm)
        if course_recent and hph < prm.mag_judge_heading_sigma_deg**2:
            s.mag.judge(innov, hph, dt)
        if innov * innov > prm.mag_gate_sigma**2 * (hph + var1):
            s.mag.gated += 1
            return
        inflate = max(1.0, prm.mag_corr_time_s / max(dt, 1e-3))
        self.heading.compass_update(h, innov, var1 * inflate)
        s.mag.accepted += 1
        s.mag_ok = True
