"""Running median filter of order N over a sample stream.

The seed paper smooths the gyro-minus-compass error with a 61st-order median filter before
differentiating it ("based on the sorting process", cheap enough for an 8-bit MCU). This one
keeps the last N samples twice: in arrival order (a ring, to know which sample leaves) and
sorted (a list kept in order with bisect), so a push costs O(log N) comparisons plus an O(N)
memmove of machine words: about a microsecond for N = 61, far below a 240 Hz or 819 Hz period.

Output at each sample is the median of the last min(N, samples seen) values: the window fills
up at the start (and after `reset`) instead of padding with invented values. For an even count
the median is the mean of the two middle values, as numpy's. The filter is causal and its state
is just the window, so feeding a stream in blocks of any size gives the same outputs as feeding
it sample by sample.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike


class RunningMedian:
    """Median of the last `order` pushed values.

    order: window length in samples (the paper: 61), >= 1.
    """

    def __init__(self, order: int) -> None:
        if order < 1:
            raise ValueError(f"median order must be >= 1, got {order}")
        self.order = int(order)
        self._ring: deque[float] = deque()
        self._sorted: list[float] = []

    def __len__(self) -> int:
        """How many values the window holds now (<= order)."""
        return len(self._ring)

    def push(self, value: float) -> float:
        """Add one finite value and return the median of the window including it."""
        if not math.isfinite(value):
            raise ValueError(f"median filter input must be finite, got {value!r}")
        ring, srt = self._ring, self._sorted
        if len(ring) == self.order:
            old = ring.popleft()
            del srt[bisect.bisect_left(srt, old)]
        ring.append(value)
        bisect.insort(srt, value)
        n = len(srt)
        mid = n // 2
        if n % 2:
            return srt[mid]
        return 0.5 * (srt[mid - 1] + srt[mid])

    def push_many(self, values: ArrayLike) -> np.ndarray:
        """`push` each value in turn; returns the medians, one per value."""
        push = self.push
        return np.fromiter((push(float(v)) for v in np.asarray(values).ravel()), dtype=float)

    @property
    def median(self) -> float:
        """Median of the current window (NaN when empty)."""
        n = len(self._sorted)
        if n == 0:
            return float("nan")
        mid = n // 2
        return self._sorted[mid] if n % 2 else 0.5 * (self._sorted[mid - 1] + self._sorted[mid])

    def reset(self, values: Iterable[float] = ()) -> None:
        """Empty the window, optionally refilled with `values` (oldest first, last `order`)."""
        vals = [float(v) for v in values][-self.order :]
        self._ring = deque(vals)
        self._sorted = sorted(vals)

    def get_state(self) -> dict[str, Any]:
        return {"order": self.order, "window": list(self._ring)}

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.order = int(state.get("order", self.order))
        self.reset(state.get("window", ()))


def running_median(values: ArrayLike, order: int) -> np.ndarray:
    """Causal running median of a whole series (see RunningMedian for the start-up rule)."""
    return RunningMedian(order).push_many(values)
