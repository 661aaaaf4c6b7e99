"""Absolute-deadline pacing for the acquisition loop.

Deadlines are k / rate_hz after the start, never "now + period": a late wake-up does not
push every later sample back. When a wake-up comes more than a whole period late (a host
stall), the deadlines that passed are counted as missed and skipped — a register-only
sensor cannot be read in the past, and catching up with a burst of reads would only
return repeated samples.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(slots=True)
class Tick:
    index: int  # deadline number since start
    deadline_s: float  # on the pacing clock
    lateness_s: float  # wake-up time minus the deadline waited for (before any skip)
    missed: int  # deadlines skipped just before this one


class DeadlineTicker:
    """Yields ticks at `rate_hz` on `clock` (seconds, monotonic)."""

    def __init__(
        self,
        rate_hz: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        start_s: float | None = None,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.period_s = 1.0 / rate_hz
        self._clock = clock
        self._sleep = sleep
        self.start_s = clock() if start_s is None else start_s
        self._next_index = 0
        self.missed_total = 0

    def wait(self) -> Tick:
        index = self._next_index
        deadline = self.start_s + index * self.period_s
        now = self._clock()
        if now < deadline:
            self._sleep(deadline - now)
            now = self._clock()
        missed = 0
        # Lateness counts from the deadline this wake-up was for, not from the one skipped to:
        # a 55 ms stall is 55 ms late, whatever the period.
        lateness_s = now - deadline
        behind = int(lateness_s / self.period_s)
        if behind >= 1:
            # Skip to the latest deadline that has passed; the skipped ones are missed.
            missed = behind
            index += behind
            deadline = self.start_s + index * self.period_s
            self.missed_total += missed
        self._next_index = index + 1
        return Tick(index, deadline, lateness_s, missed)


class LatenessStats:
    """Lateness percentiles over the last `window` ticks (a ring buffer, no allocation)."""

    def __init__(self, window: int = 4096) -> None:
        self._ring = np.zeros(window)
        self._n = 0

    def add(self, lateness_s: float) -> None:
        self._ring[self._n % len(self._ring)] = lateness_s
        self._n += 1

    @property
    def count(self) -> int:
        return self._n

    def percentiles_ms(self, *q: float) -> list[float]:
        n = min(self._n, len(self._ring))
        if n == 0:
            return [float("nan")] * len(q)
        return [float(v) * 1e3 for v in np.percentile(self._ring[:n], q)]
