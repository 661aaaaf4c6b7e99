"""How the IMU sits in the car, learned online: the rotation from the sensor's axes to the
car's FRD axes (x forward, y right, z down), with no configuration.

- Down (the mounting's roll and pitch): gravity is the mean specific force while the car
  stands or drives straight at a steady speed. Road grade and camber tilt each sample; they
  are averaged over the drive (stops and quiet stretches alike, per second of time), so one
  stop on a slope does not decide the mounting.
- Forward (the yaw): while the car speeds up or brakes the specific force moves along the
  car's x axis by the acceleration the GPS speed shows, and in a turn along its y axis by
  speed x yaw rate. Between fixes (consecutive ones, or with a receiver faster than
  `fit_span_min_s` the first and last of a run), the horizontal part of the mean specific force
  minus gravity is fitted against that acceleration (along, across) as one rotation about
  down (a least-squares angle in the level plane), which is the yaw. Body pitch and roll and
  grade changes move the force along the same axes, so they scale the fit but do not turn it.
- The fused estimator refines the yaw further with the GPS course (its mount state) when the
  declination is known.

A sudden change (the box knocked loose) shows as the turns' rotation axis leaving the learned
down, gravity at a standstill leaving it, or the acceleration's direction leaving forward;
when that evidence lasts `change_evidence_s` the learning starts over from the recent
gravity, and `changes` counts it.

Rotations: `R` with v_car = R @ v_sensor; its rows are the car's axes in sensor coordinates.
Angles are ZYX roll, pitch, yaw of the sensor's axes in the car's, degrees.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from gyrogate.estimator.fused_magcal import body_from_ned
from gyrogate.estimator.state_check import StateReader
from gyrogate.settings import setting

G_MPS2 = 9.80665
UNKNOWN_SIGMA_DEG = 180.0
_AXES = np.eye(3)  # the sensor's axes, rows (read only)
_AXES.setflags(write=False)


def rotation_from_rpy(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """R (v_car = R @ v_sensor) for ZYX angles of the sensor's axes in the car's, degrees."""
    return np.asarray(body_from_ned(yaw_deg, pitch_deg, roll_deg).T)


def rpy_from_rotation(r: np.ndarray) -> tuple[float, float, float]:
    """ZYX roll, pitch, yaw (deg) of R; yaw in [0, 360)."""
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -float(r[2, 0])))))
    roll = math.degrees(math.atan2(float(r[2, 1]), float(r[2, 2])))
    yaw = math.degrees(math.atan2(float(r[1, 0]), float(r[0, 0]))) % 360.0
    return roll, pitch, yaw


def rotation_error_deg(r_est: np.ndarray, r_true: np.ndarray) -> np.ndarray:
    """The small rotation from r_true to r_est as a vector about the car's x, y, z (deg):
    per-axis errors that mean the same for any mounting, upside down and sideways too."""
    e = r_est @ r_true.T
    angle = math.acos(max(-1.0, min(1.0, (float(np.trace(e)) - 1.0) / 2.0)))
    axis = np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
    s = _norm(axis)
    if s < 1e-12:
        return np.zeros(3)
    return np.asarray(np.degrees(angle) * axis / s)


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    return _norm(rotation_error_deg(r_a, r_b))


def _norm(v: np.ndarray) -> float:
    """np.linalg.norm of a vector, computed as it does (the square root of v.dot(v)), to the
    bit, without its argument handling (several calls per filter update)."""
    x = np.asarray(v, dtype=float)
    return math.sqrt(float(x.dot(x)))


def _unit(v: np.ndarray) -> np.ndarray:
    return np.asarray(v / _norm(v))


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors: np.cross's formula to the bit, without its ~50 us of argument
    handling (called several times per filter update)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def frame_from(down: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """R whose z row is `down` and whose x row is `forward` made perpendicular to it."""
    z = _unit(down)
    x = _across(z, forward)
    return np.vstack([x, _cross3(z, x), z])


def _across(z: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """frame_from's x row: `forward` made perpendicular to the unit vector z, unit length."""
    x = forward - float(forward @ z) * z
    if _norm(x) < 1e-6:
        # Forward along down: any horizontal axis (the sensor axis most across down).
        x = _AXES[int(np.argmin(np.abs(z)))]
        x = x - float(x @ z) * z
    return _unit(x)


def coarse_rotation(f_g: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
    """A first guess from one specific force f (g) taken as gravity alone: down from it, and
    forward the previous guess's (or the sensor's x) made horizontal."""
    forward = np.array([1.0, 0.0, 0.0]) if previous is None else previous[0]
    return frame_from(-np.asarray(f_g, dtype=float), forward)


@dataclass(frozen=True)
class MountingSettings:
    """Settings of the online mounting alignment (fused estimator's `mounting_*` keys)."""

    quiet_rate_dps: float = setting(
        3.0, unit="deg/s", doc="largest rotation rate of a quiet or straight stretch"
    )
    quiet_accel_mps2: float = setting(
        0.3, unit="m/s^2", doc="largest GPS acceleration of a quiet stretch (gravity alone)"
    )
    accel_min_mps2: float = setting(
        0.5, unit="m/s^2", doc="GPS acceleration from which a stretch counts towards forward"
    )
    fix_gap_max_s: float = setting(
        1.5, unit="s", doc="longest time between two fixes whose speeds give an acceleration"
    )
    fit_span_min_s: float = setting(
        0.8,
        unit="s",
        doc="shortest stretch between the two GPS speeds that give an acceleration: a faster "
        "receiver's fixes are taken several to a stretch (a 5 Hz receiver's speed change over "
        "one 0.2 s interval is mostly its noise, and one filter update long)",
    )
    road_camber_deg: float = setting(
        1.0,
        unit="deg",
        doc="mean roll to the right of the car on the roads driven (the crown towards the kerb "
        "in right-hand traffic, about 2 %); the learned down is corrected by it, as no average "
        "of gravity can tell it from the mounting's roll",
    )
    down_floor_deg: float = setting(
        0.5,
        unit="deg",
        doc="floor of the roll / pitch sigma: the mean camber and grade of the roads driven",
    )
    yaw_floor_deg: float = setting(0.3, unit="deg", doc="floor of the yaw sigma")
    down_corr_s: float = setting(
        10.0, unit="s", doc="how long road tilt stays correlated (gravity's averaging)"
    )
    min_quiet_s: float = setting(
        20.0, unit="s", doc="gravity averaged over at least this long before it is learned"
    )
    min_accel_fits: int = setting(
        5, unit="count", doc="stretches of acceleration above accel_min before it is learned"
    )
    learned_sigma_deg: float = setting(
        1.5, unit="deg", doc="learned once every axis's sigma is below this"
    )
    change_turn_rate_dps: float = setting(
        8.0, unit="deg/s", doc="turns from this rate check the rotation axis against down"
    )
    change_angle_deg: float = setting(
        10.0, unit="deg", doc="a turn's axis or standstill gravity this far from down is evidence"
    )
    change_yaw_deg: float = setting(
        25.0, unit="deg", doc="an acceleration this far from forward is evidence of a change"
    )
    change_evidence_s: float = setting(
        2.0,
        unit="s",
        doc="evidence that lasts this long means the mounting changed (turns, standstills and "
        "accelerations that agree with the learned axes take it back)",
    )
    recent_tau_s: float = setting(
        3.0, unit="s", doc="time constant of the recent gravity a relearning starts from"
    )


class MountingLearner:
    """Online mounting alignment. `observe` once per filter update with that update's means
    in sensor axes; `fix` with each GPS speed; `rotation()` the current estimate."""

    def __init__(self, settings: MountingSettings | None = None) -> None:
        self.settings = settings or MountingSettings()
        self.reset(None)
        self.changes = 0

    def reset(self, down: np.ndarray | None) -> None:
        """Forget what was learned; `down` (sensor axes) from recent gravity if known."""
        # What the estimate's read-outs worked out from the sums (down, the fit, the
        # rotation, the sigmas): asked for several times per filter update and unchanged
        # while the sums are (a drive's stretches that are neither quiet nor a fix), so kept
        # until the next change of the sums.
        self._memo: dict[str, Any] = {}
        self.sum_f = np.zeros(3)  # quiet specific force, g s
        self.quiet_s = 0.0
        self.sum_ff = 0.0  # sum of |f|^2 dt, g^2 s (the scatter of the quiet force)
        # The horizontal fit, d = k e^(i yaw) c: specific force minus gravity d (sensor axes)
        # against the car's acceleration c = (along, across) from GPS speed and speed x yaw
        # rate, both in g: sum of d c^T (3 x 2), of |c|^2, and of d d^T (3 x 3).
        self.s_dc = np.zeros((3, 2))
        self.s_cc = 0.0
        self.s_dd = np.zeros((3, 3))
        # And the sums of d and c: the fit takes out a constant offset of d (what gravity's
        # average misses of the roads the stretches were on).
        self.s_d = np.zeros(3)
        self.s_c = np.zeros(2)
        self.fits = 0  # stretches with an acceleration of at least accel_min
        self.pairs = 0  # all stretches fitted
        self.evidence_s = 0.0
        self.seed_down = None if down is None else _unit(np.asarray(down, dtype=float))
        self.recent_f: np.ndarray | None = None
        self.forward_hint: np.ndarray | None = None
        self._steps: deque[tuple[float, float, np.ndarray, np.ndarray]] = deque(maxlen=40)
        self._fix: tuple[float, float] | None = None
        # The first GPS speed of the stretch being gathered (the last one fitted or broken).
        self._anchor: tuple[float, float] | None = None

    # ------------------------------------------------------------------ estimate

    def down(self) -> np.ndarray | None:
        memo = self._memo
        if "down" not in memo:
            memo["down"] = _unit(-self.sum_f) if self.quiet_s > 0.0 else self.seed_down
        down: np.ndarray | None = memo["down"]
        return down

    def _level(self, down: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """_basis of the current down (`down`, what down() gives)."""
        memo = self._memo
        if "level" not in memo:
            memo["level"] = self._basis(down)
        level: tuple[np.ndarray, np.ndarray] = memo["level"]
        return level

    def _basis(self, down: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Two horizontal axes e1, e2 = down x e1 (a right-handed level pair)."""
        # frame_from(...)[0] without the two rows it would make and drop
        e1 = _across(_unit(down), _AXES[int(np.argmin(np.abs(down)))])
        return e1, _cross3(down, e1)

    def _fit(self) -> tuple[float, float, float] | None:
        """(yaw of forward in the level basis, rad; gain k; sigma of the yaw, rad)."""
        memo = self._memo
        if "fit" not in memo:
            memo["fit"] = self._fit_sums()
        fit: tuple[float, float, float] | None = memo["fit"]
        return fit

    def _fit_sums(self) -> tuple[float, float, float] | None:
        down = self.down()
        if down is None or self.s_cc <= 0.0 or not self.fits:
            return None
        e1, e2 = self._level(down)
        n = max(self.pairs, 1)
        # np.outer's own product (one broadcast multiply) without its argument handling
        s_d = self.s_d[:, None]
        s_dc = self.s_dc - s_d * self.s_c[None, :] / n
        s_cc = self.s_cc - float(self.s_c @ self.s_c) / n
        s_dd = self.s_dd - s_d * self.s_d[None, :] / n
        if s_cc <= 0.0:
            return None
        sa, sb = s_dc[:, 0], s_dc[:, 1]
        re = float(sa @ e1 + sb @ e2)
        im = float(sa @ e2 - sb @ e1)
        k = math.hypot(re, im) / s_cc
        if k <= 0.0:
            return None
        horiz = float(e1 @ s_dd @ e1 + e2 @ s_dd @ e2)
        resid = max(horiz - k * k * s_cc, 0.0)
        noise2 = resid / (2.0 * max(self.pairs - 2, 1))
        return math.atan2(im, re), k, math.sqrt(noise2 / s_cc) / k

    def forward(self) -> np.ndarray | None:
        fit = self._fit()
        down = self.down()
        if fit is None or down is None:
            return None
        e1, e2 = self._level(down)
        return np.asarray(math.cos(fit[0]) * e1 + math.sin(fit[0]) * e2)

    def rotation(
        self, previous: np.ndarray | None = None, use_forward: bool = True
    ) -> np.ndarray | None:
        """The current estimate, or None before anything is known; without a forward fit yet
        (or with use_forward False), forward is the previous estimate's (or the hint's) made
        horizontal."""
        down = self.down()
        if down is None:
            return None
        fwd = self.forward() if use_forward else None
        if fwd is not None:
            # Then it is the sums' alone.
            memo = self._memo
            if "rotation" not in memo:
                memo["rotation"] = self._rotation(down, fwd)
            r: np.ndarray = memo["rotation"]
            return r.copy()
        fwd = self.forward_hint if previous is None else previous[0]
        if fwd is None:
            fwd = np.array([1.0, 0.0, 0.0])
        return self._rotation(down, fwd)

    def _rotation(self, down: np.ndarray, fwd: np.ndarray) -> np.ndarray:
        r = frame_from(down, fwd)
        if self.quiet_s > 0.0 and self.settings.road_camber_deg:
            # Gravity averaged over the roads comes out rolled right by the camber.
            c = math.radians(self.settings.road_camber_deg)
            cc, sc = math.cos(c), math.sin(c)
            r = np.array([[1.0, 0.0, 0.0], [0.0, cc, sc], [0.0, -sc, cc]]) @ r
        return r

    def sigmas_deg(self) -> tuple[float, float, float]:
        """1-sigma of roll, pitch, yaw (deg)."""
        memo = self._memo
        if "sigmas" not in memo:
            memo["sigmas"] = self._sigmas_deg()
        sigmas: tuple[float, float, float] = memo["sigmas"]
        return sigmas

    def _sigmas_deg(self) -> tuple[float, float, float]:
        s = self.settings
        if self.quiet_s > 0.0:
            mean = self.sum_f / self.quiet_s
            scatter = max(self.sum_ff / self.quiet_s - float(mean @ mean), 0.0)
            n_eff = max(self.quiet_s / s.down_corr_s, 1.0)
            tilt = math.degrees(math.sqrt(scatter / n_eff) / max(_norm(mean), 0.1))
            tilt = math.hypot(tilt, s.down_floor_deg)
        else:
            tilt = UNKNOWN_SIGMA_DEG if self.seed_down is None else 5.0
        fit = self._fit()
        if fit is None:
            return tilt, tilt, UNKNOWN_SIGMA_DEG
        yaw = math.hypot(math.degrees(fit[2]), s.yaw_floor_deg)
        return tilt, tilt, min(yaw, UNKNOWN_SIGMA_DEG)

    @property
    def learned(self) -> bool:
        s = self.settings
        if self.quiet_s < s.min_quiet_s or self.fits < s.min_accel_fits:
            return False
        return max(self.sigmas_deg()) < s.learned_sigma_deg

    # ------------------------------------------------------------------ evidence

    def observe(
        self,
        t_s: float,
        dt_s: float,
        f_g: np.ndarray,
        rate_dps: np.ndarray,
        still: bool,
        a_long_mps2: float | None,
    ) -> bool:
        """One filter update's means in sensor axes: specific force f_g (g), bias-free rate
        (deg/s); still: the car stands; a_long: the GPS acceleration now (None: no GPS).
        Returns True when the mounting was found to have changed (and learning restarted)."""
        s = self.settings
        f = np.asarray(f_g, dtype=float)
        w = np.asarray(rate_dps, dtype=float)
        rate = _norm(w)
        alpha = min(1.0, dt_s / s.recent_tau_s)
        recent = self.recent_f
        self.recent_f = f.copy() if recent is None else recent + alpha * (f - recent)
        self._steps.append((t_s, dt_s, f.copy(), w.copy()))
        if self.seed_down is None and self.quiet_s == 0.0:
            self.seed_down = _unit(-f)
            self._memo = {}
        quiet = rate < s.quiet_rate_dps and (
            still or (a_long_mps2 is not None and abs(a_long_mps2) < s.quiet_accel_mps2)
        )
        down = self.down()
        if down is not None and (self.quiet_s >= s.min_quiet_s or self.fits):
            evidence = None
            if rate > s.change_turn_rate_dps:
                evidence = _angle_deg(abs(float(w @ down)), rate) > s.change_angle_deg
            elif still:
                f_norm = _norm(f)
                evidence = _angle_deg(float(-f @ down), f_norm) > s.change_angle_deg
            if evidence is not None:
                step = dt_s if evidence else -dt_s
                self.evidence_s = max(0.0, self.evidence_s + step)
            if self.evidence_s >= s.change_evidence_s:
                self._changed()
                return True
        if quiet:
            self.sum_f += f * dt_s
            self.sum_ff += float(f @ f) * dt_s
            self.quiet_s += dt_s
            self._memo = {}
        return False

    def fix(self, t_s: float, speed_mps: float, latency_s: float) -> bool:
        """One GPS speed (t_s: the fix's time, latency_s: how much older its solution is).
        With the one that started the stretch (the previous one, or with fixes faster than
        fit_span_min_s the first of a run of them) it makes the car's acceleration (along:
        the speed's change; across: mean speed x the yaw rate about down), fitted against the
        IMU's mean specific force minus gravity over the same time. Returns True on a
        change."""
        s = self.settings
        last, self._fix = self._fix, (t_s, speed_mps)
        if last is None or not 0.0 < t_s - last[0] <= s.fix_gap_max_s or self._anchor is None:
            self._anchor = (t_s, speed_mps)  # the stretch is broken: a new one starts here
            return False
        prev = self._anchor
        if t_s - prev[0] < s.fit_span_min_s:
            return False  # a faster receiver: the stretch goes on to the next fix
        self._anchor = (t_s, speed_mps)
        down = self.down()
        if down is None or self.quiet_s <= 0.0:
            return False
        lo, hi = prev[0] - latency_s, t_s - latency_s
        rows = [(dt, f, w) for (t, dt, f, w) in self._steps if lo < t <= hi]
        # Straight stretches only: in a turn the acceleration is across the path, which the
        # car's side slip turns away from the car's y axis by degrees.
        if len(rows) < 2 or max(_norm(w) for _, _, w in rows) >= s.quiet_rate_dps:
            return False
        span = sum(dt for dt, _, _ in rows)
        f_mean = sum((f * dt for dt, f, _ in rows), np.zeros(3)) / span
        w_mean = sum((w * dt for dt, _, w in rows), np.zeros(3)) / span
        along = (speed_mps - prev[1]) / (t_s - prev[0]) / G_MPS2
        # What little turning a straight stretch has (a lane change, a bend) is across.
        across = 0.5 * (speed_mps + prev[1]) * math.radians(float(w_mean @ down)) / G_MPS2
        d = f_mean - self.sum_f / self.quiet_s
        c = np.array([along, across])
        c2 = float(c @ c)
        strong = c2 >= (s.accel_min_mps2 / G_MPS2) ** 2
        fit = self._fit()
        if strong and fit is not None and self.fits >= s.min_accel_fits:
            e1, e2 = self._level(down)
            # The acceleration's direction against the fit's: d c* should point along yaw.
            re = float(d @ e1) * along + float(d @ e2) * across
            im = float(d @ e2) * along - float(d @ e1) * across
            off = math.degrees(wrap_pi(math.atan2(im, re) - fit[0]))
            # Evidence only when the IMU sees an acceleration as strong as the GPS does and the
            # fit knows forward: the GPS speed's noise alone makes a "strong" acceleration now
            # and then, against which the force of the road's changing grade points anywhere.
            felt = math.hypot(float(d @ e1), float(d @ e2)) * G_MPS2
            seen = felt >= s.accel_min_mps2 and math.degrees(fit[2]) < s.change_yaw_deg
            span = t_s - prev[0]
            if abs(off) > s.change_yaw_deg:
                if seen:
                    self.evidence_s += span
                    if self.evidence_s >= s.change_evidence_s:
                        self._changed()
                        return True
                return False
            if seen:
                self.evidence_s = max(0.0, self.evidence_s - span)
        self._memo = {}
        if strong:
            self.fits += 1
        self.s_dc += d[:, None] * c[None, :]
        self.s_cc += c2
        self.s_dd += d[:, None] * d[None, :]
        self.s_d += d
        self.s_c += c
        self.pairs += 1
        return False

    def _changed(self) -> None:
        recent = self.recent_f
        previous = self.rotation()
        hint = None if previous is None else previous[0]
        changes = self.changes + 1
        self.reset(None if recent is None else -recent)
        self.recent_f = recent
        self.forward_hint = hint
        self.changes = changes

    # ------------------------------------------------------------------ state

    def to_dict(self) -> dict[str, Any]:
        def vec(v: np.ndarray | None) -> list[Any] | None:
            return None if v is None else np.asarray(v, dtype=float).tolist()

        return {
            "sum_f": vec(self.sum_f),
            "quiet_s": self.quiet_s,
            "sum_ff": self.sum_ff,
            "s_dc": vec(self.s_dc),
            "s_cc": self.s_cc,
            "s_dd": vec(self.s_dd),
            "s_d": vec(self.s_d),
            "s_c": vec(self.s_c),
            "fits": self.fits,
            "pairs": self.pairs,
            "evidence_s": self.evidence_s,
            "seed_down": vec(self.seed_down),
            "recent_f": vec(self.recent_f),
            "forward_hint": vec(self.forward_hint),
            "changes": self.changes,
            # The last filter updates' means (t, dt, f x3, rate x3) and the last GPS speed.
            "steps": [[t, dt, *f.tolist(), *w.tolist()] for t, dt, f, w in self._steps],
            "fix": None if self._fix is None else list(self._fix),
            "anchor": None if self._anchor is None else list(self._anchor),
        }

    @staticmethod
    def check(state: Any) -> None:
        """InvalidStateError unless `state` is what to_dict gives, finite and in range."""
        r = StateReader(state, "mounting.")
        r.array("sum_f", (3,), 1e12)
        r.number("quiet_s", 0.0, 1e12)
        r.number("sum_ff", 0.0, 1e14)
        r.array("s_dc", (3, 2), 1e12)
        r.number("s_cc", 0.0, 1e12)
        r.array("s_dd", (3, 3), 1e14)
        r.array("s_d", (3,), 1e12)
        r.array("s_c", (2,), 1e12)
        for name in ("fits", "pairs", "changes"):
            r.count(name)
        r.number("evidence_s", 0.0, 1e12)
        for name in ("seed_down", "recent_f", "forward_hint"):
            if r.state.get(name) is not None:
                r.array(name, (3,), 1e3)
        r.array("steps", (-1, 8), np.array([1e11, 1e6] + [1e3] * 3 + [1e4] * 3))
        for name in ("fix", "anchor"):
            if r.state.get(name) is not None:
                r.array(name, (2,), np.array([1e11, 1e4]))

    def set_state(self, d: Mapping[str, Any]) -> None:
        def vec(v: Any) -> np.ndarray | None:
            return None if v is None else np.array(v, dtype=float)

        self.reset(None)
        self.sum_f = np.array(d["sum_f"], dtype=float)
        self.quiet_s = float(d["quiet_s"])
        self.sum_ff = float(d["sum_ff"])
        self.s_dc = np.array(d["s_dc"], dtype=float)
        self.s_cc = float(d["s_cc"])
        self.s_dd = np.array(d["s_dd"], dtype=float)
        self.s_d = np.array(d["s_d"], dtype=float)
        self.s_c = np.array(d["s_c"], dtype=float)
        self.fits = int(d["fits"])
        self.pairs = int(d["pairs"])
        self.evidence_s = float(d["evidence_s"])
        self.seed_down = vec(d["seed_down"])
        self.recent_f = vec(d["recent_f"])
        self.forward_hint = vec(d["forward_hint"])
        self.changes = int(d["changes"])
        for row in d["steps"]:
            v = [float(x) for x in row]
            self._steps.append((v[0], v[1], np.array(v[2:5]), np.array(v[5:8])))
        fix = d["fix"]
        self._fix = None if fix is None else (float(fix[0]), float(fix[1]))
        # A state saved before stretches spanned several fixes: its last fix starts the next.
        anchor = d.get("anchor", fix)
        self._anchor = None if anchor is None else (float(anchor[0]), float(anchor[1]))
        self._memo = {}


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _angle_deg(cos_part: float, norm: float) -> float:
    """Angle whose cosine is cos_part / norm, degrees."""
    if norm <= 0.0:
        return 0.0
    return math.degrees(math.acos(max(-1.0, min(1.0, cos_part / norm))))
