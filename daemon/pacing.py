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
        self.index = -1  # of the deadline last waited for
        self.deadline_s = self.start_s
        self.missed = 0  # deadlines skipped just before it

    def wait(self) -> Tick:
        lateness_s = self.sleep_to_next()
        return Tick(self.index, self.deadline_s, lateness_s, self.missed)

    def sleep_to_next(self) -> float:
        """Sleep to the next deadline; returns the lateness (s). The deadline's number, time
        and the deadlines skipped just before it are left in `index`, `deadline_s` and
        `missed`: the acquisition loop calls this per poll and allocates nothing."""
        index = self._next_index
        deadline = self.start_s + index * self.period_s
        now = self._clock()
        if now < deadline:
            self._sleep(deadline - now)
            now = self._clock()
        # Lateness counts from the deadline this wake-up was for, not from the one skipped to:
        # a 55 ms stall is 55 ms late, whatever the period.
        lateness_s = now - deadline
        behind = int(lateness_s / self.period_s)
        if behind >= 1:
            # Skip to the latest deadline that has passed; the skipped ones are missed.
            index += behind
            deadline = self.start_s + index * self.period_s
            self.missed_total += behind
            self.missed = behind
        else:
            self.missed = 0
        self.index = index
        self.deadline_s = deadline
        self._next_index = index + 1
        return lateness_s


class LatenessStats:
    """Lateness percentiles over the last `window` ticks (a ring buffer, no allocation)."""

    def __init__(self, window: int = 4096) -> None:
        self._ring = np.zeros(window)
        self._n = 0

    def add(self, lateness_s: float) -> None:
        self._ring[self._n % len(self._ring)] = lateness_s
        self._n += 1

    def add_many(self, lateness_s: np.ndarray) -> None:
        """Several ticks at once, oldest first (one block's, from the acquisition thread)."""
        size = len(self._ring)
        values = np.asarray(lateness_s, dtype=float)
        kept = values[-size:]
        start = (self._n + len(values) - len(kept)) % size
        first = min(len(kept), size - start)
        self._ring[start : start + first] = kept[:first]
        self._ring[: len(kept) - first] = kept[first:]
        self._n += len(values)

    @property
    def window(self) -> np.ndarray:
        """The lateness values kept (s), in ring order (not time order)."""
        return self._ring[: min(self._n, len(self._ring))]

    @property
    def count(self) -> int:
        return self._n

    def percentiles_ms(self, *q: float, last: int | None = None) -> list[float]:
        """Percentiles (ms) of the lateness kept, or of the `last` ticks' only: a window kept
        longer (a benchmark's whole run) would otherwise cost each status a sort of it all."""
        size = len(self._ring)
        n = min(self._n, size)
        if n == 0:
            return [float("nan")] * len(q)
        if last is None or last >= n:
            values = self._ring[:n]
        else:
            end = self._n % size  # one past the newest
            values = (
                self._ring[end - last : end]
                if end >= last
                else np.concatenate((self._ring[end - last :], self._ring[:end]))
            )
        return [float(v) * 1e3 for v in np.percentile(values, q)]
