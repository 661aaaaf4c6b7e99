"""The one retry delay of the project: capped exponential growth with jitter.

Every retry loop (re-probing the IMU, reopening the GPS port, bringing the modem up,
reconnecting to the broker, the pump's next send) draws its delays here, so they share one
rule: the delay never exceeds `max_s`, and it is drawn below the nominal value so that many
gateways that lost the same cell tower do not come back in step.
"""

from __future__ import annotations

import random

# An initial delay of 0 would stay 0 under multiplication; the first failure grows it from here.
_GROWTH_FLOOR_S = 0.01


class Backoff:
    """Delays initial_s, initial_s * factor, ... capped at max_s, each drawn uniformly from
    [nominal * (1 - jitter), nominal] (jitter 0.5: between half and all of it)."""

    def __init__(
        self,
        initial_s: float,
        max_s: float,
        factor: float = 2.0,
        jitter: float = 0.5,
        rng: random.Random | None = None,
    ) -> None:
        if initial_s < 0 or max_s < 0:
            raise ValueError(f"backoff delays must be >= 0 (initial_s={initial_s}, max_s={max_s})")
        if factor < 1.0:
            raise ValueError(f"backoff factor must be >= 1, not {factor}")
        if not 0.0 <= jitter <= 1.0:
            raise ValueError(f"backoff jitter must be in [0, 1], not {jitter}")
        self.initial_s = initial_s
        self.max_s = max_s
        self.factor = factor
        self.jitter = jitter
        self._rng = rng or random.Random()
        self._nominal_s = min(initial_s, max_s)
        self.attempts = 0

    @property
    def nominal_s(self) -> float:
        """The nominal value of the next delay (before jitter)."""
        return self._nominal_s

    def next_delay_s(self) -> float:
        """The delay before the next attempt; each call counts one failure."""
        nominal = self._nominal_s
        self._nominal_s = min(self.max_s, max(nominal * self.factor, _GROWTH_FLOOR_S))
        self.attempts += 1
        return nominal * (1.0 - self.jitter * self._rng.random())

    def reset(self) -> None:
        """Success: the next delay is initial_s again."""
        self._nominal_s = min(self.initial_s, self.max_s)
        self.attempts = 0
