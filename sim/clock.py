"""Clocks for the simulated world: real time, accelerated time and hand-stepped time.

Emulators read the time from a clock object so that the same device runs in real time (the
daemon on the bench), faster than real time (tests, the demo) or stepped by a test.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now_s(self) -> float:
        """Seconds of simulated time since the clock started; never decreases."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Block the calling thread until simulated time `t_s`."""
        ...


class RealClock:
    """Simulated time is wall time (monotonic) since construction, plus `start_s`."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t0 = time.monotonic() - start_s

    def now_s(self) -> float:
        return time.monotonic() - self._t0

    def sleep_until(self, t_s: float) -> None:
        delay = t_s - self.now_s()
        if delay > 0:
            time.sleep(delay)


class ScaledClock:
    """Simulated time runs `speed` times faster than wall time, from `start_s`."""

    def __init__(self, speed: float = 1.0, start_s: float = 0.0) -> None:
        if speed <= 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.speed = speed
        self.start_s = start_s
        self._t0 = time.monotonic()

    def now_s(self) -> float:
        return self.start_s + (time.monotonic() - self._t0) * self.speed

    def sleep_until(self, t_s: float) -> None:
        delay = (t_s - self.now_s()) / self.speed
        if delay > 0:
            time.sleep(delay)


class ManualClock:
    """Time moves only when a test calls `advance` or `set`; sleepers wake when it passes."""

    def __init__(self, t_s: float = 0.0) -> None:
        self._t_s = t_s
        self._cond = threading.Condition()

    def now_s(self) -> float:
        return self._t_s

    def advance(self, dt_s: float) -> None:
        self.set(self._t_s + dt_s)

    def set(self, t_s: float) -> None:
        if t_s < self._t_s:
            raise ValueError("a ManualClock never goes backwards")
        with self._cond:
            self._t_s = t_s
            self._cond.notify_all()

    def sleep_until(self, t_s: float) -> None:
        with self._cond:
            self._cond.wait_for(lambda: self._t_s >= t_s)
