"""Trapezoidal integration of a rate sampled at (possibly irregular) timestamps.

The seed paper's eq. (1) prints

    phi(i) = phi(i-1) + (omega(i) - omega(i-1)) / 2 * dt

which is a typo: the trapezoidal rule *adds* the two rates,

    phi(i) = phi(i-1) + (omega(i) + omega(i-1)) / 2 * dt.

(The printed difference would integrate the rate's change, i.e. return the rate itself times
dt/2, and never accumulate a constant turn.) Both forms here use the sum.

dt comes from the timestamps, so any sample rate and any jitter is fine. A step longer than
`max_dt_s` (a gap in the recording) is not integrated at all: the rates at its two ends say
nothing trustworthy about what happened in between, and one huge trapezoid would be worse than
none. Callers that know better (re-aligning to a compass after a gap) look at `gap` flags.
Steps with dt <= 0 (duplicate timestamps) contribute nothing either.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

DEFAULT_MAX_DT_S = 1.0
"""Longest step integrated, seconds. Far above any sample period (the slowest recording,
40 Hz, has 0.025 s) and any scheduling jitter, short enough that a turn missed in a dropout
stays small."""


def trapezoid_increments(
    rate: ArrayLike, t_s: ArrayLike, max_dt_s: float = DEFAULT_MAX_DT_S
) -> np.ndarray:
    """Per-sample increments (rate units x s) of the trapezoidal rule; element 0 is 0.

    rate: (N,) or (N, k), in any unit per second; t_s: (N,) seconds, non-decreasing.
    Steps with dt > max_dt_s or dt <= 0 give 0. NaN rates give NaN increments.
    """
    r = np.asarray(rate, dtype=float)
    t = np.asarray(t_s, dtype=float)
    if r.shape[0] != t.shape[0]:
        raise ValueError(f"rate has {r.shape[0]} samples, t_s has {t.shape[0]}")
    inc = np.zeros_like(r)
    if len(t) < 2:
        return inc
    dt = np.diff(t)
    dt = np.where((dt > max_dt_s) | (dt <= 0.0), 0.0, dt)
    if r.ndim > 1:
        dt = dt.reshape((-1,) + (1,) * (r.ndim - 1))
    inc[1:] = 0.5 * (r[1:] + r[:-1]) * dt
    return inc


def integrate_trapezoid(
    rate: ArrayLike,
    t_s: ArrayLike,
    initial: float | ArrayLike = 0.0,
    max_dt_s: float = DEFAULT_MAX_DT_S,
) -> np.ndarray:
    """Cumulative trapezoidal integral of `rate` over `t_s`, starting at `initial` at t_s[0].

    Same shapes and gap rule as `trapezoid_increments`. Exact for a rate linear in time
    between samples (e.g. a constant angular acceleration).
    """
    inc = trapezoid_increments(rate, t_s, max_dt_s)
    out: np.ndarray = np.asarray(initial, dtype=float) + np.cumsum(inc, axis=0)
    return out


class TrapezoidIntegrator:
    """Streaming trapezoidal integrator of one scalar rate: feed samples one at a time, in
    blocks of any size, and get the same values as `integrate_trapezoid` on the whole series.

    value: the integral so far (rate units x s), starting at `initial`.
    gap: True when the last `step` did not integrate because dt > max_dt_s.
    gaps: how many such steps were seen.
    """

    def __init__(self, initial: float = 0.0, max_dt_s: float = DEFAULT_MAX_DT_S) -> None:
        self.max_dt_s = float(max_dt_s)
        self.value = float(initial)
        self.gap = False
        self.gaps = 0
        self._t_prev: float | None = None
        self._rate_prev = 0.0

    def step(self, t_s: float, rate: float) -> float:
        """Add the sample (t_s, rate) and return the integral at t_s."""
        self.gap = False
        if self._t_prev is not None:
            dt = t_s - self._t_prev
            if dt > self.max_dt_s:
                self.gap = True
                self.gaps += 1
            elif dt > 0.0:
                self.value += 0.5 * (rate + self._rate_prev) * dt
        self._t_prev = t_s
        self._rate_prev = rate
        return self.value

    def reset(self, value: float) -> None:
        """Set the integral to `value` at the last sample (keeps the time base)."""
        self.value = float(value)

    def get_state(self) -> dict[str, Any]:
        return {
            "value": self.value,
            "t_prev": self._t_prev,
            "rate_prev": self._rate_prev,
            "gaps": self.gaps,
        }

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.value = float(state["value"])
        t_prev = state.get("t_prev")
        self._t_prev = None if t_prev is None else float(t_prev)
        self._rate_prev = float(state.get("rate_prev", 0.0))
        self.gaps = int(state.get("gaps", 0))


def trapezoid_step(rate_prev: float, rate: float, dt_s: float) -> float:
    """One trapezoid, (rate_prev + rate) / 2 * dt_s, for per-sample loops that keep their own
    time base. Not finite-checked: callers guard dt."""
    return 0.5 * (rate_prev + rate) * dt_s if math.isfinite(dt_s) else 0.0
