"""`paper`: dynamic gyro bias compensation as the seed paper (Miletiev et al., ICEST 2013) does it.

The chain (the paper's Figures 2 and 3), per IMU sample, on top of the shared pipeline of
estimator.baselines (EKF pitch/roll fed with the *corrected* gyro, tilt-compensated compass plus
declination, trapezoidal integration):

    e_z = integrated gyro heading - compass heading      (kept continuous across 0/360)
    m_z = 61st-order running median of e_z               (removes the compass's fast errors)
    d_z = (m_z(t) - m_z(t - W)) / W                      (the differentiator, window W)
    b_z <- b_z + K_z * d_z * dt                          (fed back as the Z bias)

and the same for X against the EKF roll and Y against the EKF pitch (the gyro X/Y rates
integrated into a gyro-only roll and pitch). Since the gyro heading integrates w - b, the
derivative of e_z is the bias residual b_true - b_z (plus the compass error's own rate), so the
loop drives the residual to zero with time constant 1/K_z; the window W and the median keep its
input smooth. The paper gives neither gain nor window, only the median's order; the defaults
below are chosen for a stable loop (K * W / 2 << 1: the differentiator delays by W / 2).

What the loop does not do, faithfully: it corrects the heading's *rate*, never its offset. The
heading starts at the compass heading, and whatever it accumulates while the bias is still
wrong (about initial bias error / K) or while the magnetometer is gone stays in it. That is why
the bias starts from the static calibration (the first `static_samples` at rest) and the loop
takes over from there. With the magnetometer lost the Z loop is held (bias frozen, heading from
the gyro alone) and restarts on fresh compass data; X and Y do not need the magnetometer. A gap
in the timestamps restarts all three loops.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from gyrogate.estimator.angles import wrap180_scalar
from gyrogate.estimator.api import EstimatorContext
from gyrogate.estimator.baselines import GyroHeadingSettings, StaticEstimator, StaticSettings
from gyrogate.estimator.median import RunningMedian


@dataclass(frozen=True)
class PaperSettings(StaticSettings):
    """The paper's method's parameters (plus StaticSettings: euler_rates, max_dt_s, tilt,
    static_samples — the initial bias comes from the static calibration).

    median_order: order of the running median on each error signal, samples (the paper: 61,
        0.25 s at 240 Hz). Default 61.
    diff_window_s: differentiator window W, seconds: the slope is taken between the median
        output now and W seconds ago. Fed back through the loop's integration this amounts
        to a W-long moving average of the error, so longer is smoother but delays the loop
        by W / 2. Default 2.0.
    loop_gain_z_per_s: K_z, 1/s: bias correction per second per deg/s of measured residual
        (loop time constant 1/K_z). The heading follows the compass low-passed with this time
        constant, and lags a drifting bias by (bias change) / K_z. Default 0.03 (33 s).
    loop_gain_xy_per_s: K_x = K_y, 1/s, against roll and pitch. With the tilt EKF's own time
        constant T (about 29 s by default) the X/Y loop is a second-order system with damping
        1 / (2 sqrt(K T)): 0.66 at the default 0.02.
    xy_loops: compensate X and Y too (the paper does). Default True.
    bias_limit_dps: the loops never push a bias beyond +-this, deg/s (the ADIS16405's initial
        bias error is +-3). Default 5.0.
    """

    median_order: int = 61
    diff_window_s: float = 2.0
    loop_gain_z_per_s: float = 0.03
    loop_gain_xy_per_s: float = 0.02
    xy_loops: bool = True
    bias_limit_dps: float = 5.0


class NullLoop:
    """One axis of the compensation: error -> running median -> windowed differentiator.

    `push(t_s, error_deg)` returns the differentiator output in deg/s (0 until the history
    spans the window). `reset()` forgets the history (after a jump in the error: re-alignment,
    magnetometer loss, a gap).
    """

    def __init__(self, median_order: int, window_s: float) -> None:
        self.window_s = float(window_s)
        self.median = RunningMedian(median_order)
        self._hist: deque[tuple[float, float]] = deque()
        self._last_error: float | None = None

    def reset(self) -> None:
        self.median.reset()
        self._hist.clear()
        self._last_error = None

    def push(self, t_s: float, error_deg: float) -> float:
        # Keep the error continuous: a heading error near +-180 must not flip sign.
        if self._last_error is not None:
            error_deg = self._last_error + wrap180_scalar(error_deg - self._last_error)
        self._last_error = error_deg
        m = self.median.push(error_deg)
        hist = self._hist
        hist.append((t_s, m))
        w = self.window_s
        while len(hist) > 2 and t_s - hist[1][0] >= w:
            hist.popleft()
        t0, m0 = hist[0]
        span = t_s - t0
        if span < w or span <= 0.0:
            return 0.0
        return float((m - m0) / span)

    def get_state(self) -> dict[str, Any]:
        return {
            "median": self.median.get_state(),
            "history": [list(h) for h in self._hist],
            "last_error": self._last_error,
        }

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.median.set_state(state["median"])
        self._hist = deque((float(t), float(m)) for t, m in state["history"])
        last = state.get("last_error")
        self._last_error = None if last is None else float(last)


class PaperEstimator(StaticEstimator):
    """The seed paper's dynamic bias compensation (see the module docstring)."""

    name: ClassVar[str] = "paper"
    settings_class: ClassVar[type[GyroHeadingSettings]] = PaperSettings
    settings: PaperSettings

    def __init__(self, context: EstimatorContext | None = None, **params: Any) -> None:
        super().__init__(context, **params)
        s = self.settings
        self.loops = [NullLoop(s.median_order, s.diff_window_s) for _ in range(3)]
        # Gyro-only roll and pitch (degrees) that the X and Y loops compare with the EKF.
        self.gyro_roll_deg: float | None = None
        self.gyro_pitch_deg: float | None = None
        self._euler_prev = (0.0, 0.0)
        self.mag_lost_samples = 0

    def _reset_loops(self) -> None:
        for loop in self.loops:
            loop.reset()
        self.gyro_roll_deg = None
        self.gyro_pitch_deg = None

    def _on_realign(self, old_deg: float, new_deg: float) -> None:
        self.loops[2].reset()

    def _after_sample(
        self, t: float, dt: float, gap: bool, compass_deg: float, rates: tuple[float, float, float]
    ) -> None:
        s = self.settings
        tilt = self.tilt
        phi, th = tilt.roll_rad, tilt.pitch_rad
        cx, cy, cz = rates
        # The gyro-only roll and pitch follow the same Euler kinematics as the EKF's predict,
        # so that the X and Y errors measure only what the accelerometer corrected (body
        # rates alone would differ from Euler rates by r sin(roll) in every turn).
        sp, cp = math.sin(phi), math.cos(phi)
        ct = math.cos(th)
        tt = math.sin(th) / ct if abs(ct) > 1e-3 else 0.0
        roll_rate = cx + (cy * sp + cz * cp) * tt
        pitch_rate = cy * cp - cz * sp
        if gap:
            self._reset_loops()
        elif self.gyro_roll_deg is not None and dt > 0.0:
            rp, pp = self._euler_prev
            assert self.gyro_pitch_deg is not None  # set together with the roll
            self.gyro_roll_deg += 0.5 * (rp + roll_rate) * dt
            self.gyro_pitch_deg += 0.5 * (pp + pitch_rate) * dt
        self._euler_prev = (roll_rate, pitch_rate)
        if self.calibrating or not tilt.initialised:
            return
        roll_deg, pitch_deg = math.degrees(phi), math.degrees(th)
        if self.gyro_roll_deg is None:
            self.gyro_roll_deg, self.gyro_pitch_deg = roll_deg, pitch_deg
        bias = self.bias_dps
        lim = s.bias_limit_dps
        if s.xy_loops:
            k = s.loop_gain_xy_per_s * dt
            assert self.gyro_pitch_deg is not None  # set together with the roll
            dx = self.loops[0].push(t, self.gyro_roll_deg - roll_deg)
            dy = self.loops[1].push(t, self.gyro_pitch_deg - pitch_deg)
            bias[0] = min(lim, max(-lim, bias[0] + k * dx))
            bias[1] = min(lim, max(-lim, bias[1] + k * dy))
        if compass_deg == compass_deg and self.aligned:
            dz = self.loops[2].push(t, self.heading_deg - compass_deg)
            bias[2] = min(lim, max(-lim, bias[2] + s.loop_gain_z_per_s * dt * dz))
        else:
            # Magnetometer lost: hold the bias, let the gyro carry the heading, and start the
            # Z loop afresh when the compass returns.
            self.mag_lost_samples += 1
            self.loops[2].reset()

    def get_state(self) -> dict[str, Any]:
        state: dict[str, Any] = super().get_state()
        state["loops"] = [loop.get_state() for loop in self.loops]
        state["gyro_roll_deg"] = self.gyro_roll_deg
        state["gyro_pitch_deg"] = self.gyro_pitch_deg
        state["euler_prev"] = list(self._euler_prev)
        state["mag_lost_samples"] = self.mag_lost_samples
        return state

    def set_state(self, state: Mapping[str, Any]) -> None:
        super().set_state(state)
        for loop, ls in zip(self.loops, state["loops"], strict=True):
            loop.set_state(ls)
        gr, gp = state.get("gyro_roll_deg"), state.get("gyro_pitch_deg")
        self.gyro_roll_deg = None if gr is None else float(gr)
        self.gyro_pitch_deg = None if gp is None else float(gp)
        ep = state.get("euler_prev", (0.0, 0.0))
        self._euler_prev = (float(ep[0]), float(ep[1]))
        self.mag_lost_samples = int(state.get("mag_lost_samples", 0))
