"""Checks for a saved estimator state before any of it is used.

A state file is input from outside the process (a disk, a power cut, a hand edit): one NaN
restored into a filter makes every later estimate NaN, and a huge value overflows the next
update. Each field is read through one of these checks; a failure raises InvalidStateError
naming the field, and nothing of the state has been applied by then.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from gyrogate.estimator.api import InvalidStateError


class StateReader:
    """Reads the fields of one state mapping, checking type, shape, finiteness and range.

    where: a prefix for the field names in error messages (e.g. "mag.").
    """

    def __init__(self, state: Any, where: str = "") -> None:
        if not isinstance(state, Mapping):
            raise InvalidStateError(f"{where or 'state'}: not a mapping")
        self.state = state
        self.where = where

    def _get(self, name: str) -> Any:
        try:
            return self.state[name]
        except KeyError:
            raise InvalidStateError(f"{self.where}{name}: missing") from None

    def fail(self, name: str, why: str) -> InvalidStateError:
        return InvalidStateError(f"{self.where}{name}: {why}")

    def sub(self, name: str) -> StateReader:
        return StateReader(self._get(name), f"{self.where}{name}.")

    def flag(self, name: str) -> bool:
        v = self._get(name)
        if not isinstance(v, bool | int) or v not in (0, 1):
            raise self.fail(name, f"{v!r} is not a boolean")
        return bool(v)

    def count(self, name: str) -> int:
        v = self._get(name)
        if isinstance(v, bool) or not isinstance(v, int | float) or v != v or v < 0:
            raise self.fail(name, f"{v!r} is not a count")
        if v > 2**62 or v != int(v):
            raise self.fail(name, f"{v!r} is not a count")
        return int(v)

    def number(self, name: str, lo: float, hi: float, *, optional: bool = False) -> float | None:
        """A finite number in [lo, hi]; None allowed when optional."""
        v = self._get(name)
        if v is None and optional:
            return None
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(name, f"{v!r} is not a number")
        x = float(v)
        if not math.isfinite(x) or not lo <= x <= hi:
            raise self.fail(name, f"{x!r} is not a finite number in [{lo:g}, {hi:g}]")
        return x

    def array(
        self,
        name: str,
        shape: tuple[int, ...],
        bound: float | np.ndarray,
        *,
        nan_ok: np.ndarray | bool = False,
    ) -> np.ndarray:
        """An array of this shape (-1: any length) with |x| <= bound (per column when an
        array); nan_ok: where NaN (stored as null) may stand for a missing value."""
        v = self._get(name)
        try:
            a = np.array(v, dtype=float)
        except (TypeError, ValueError) as e:
            raise self.fail(name, f"not an array of numbers ({e})") from None
        if len(shape) > 1 and a.size == 0 and shape[0] == -1:
            a = a.reshape((0, *shape[1:]))
        if a.ndim != len(shape) or any(
            n not in (-1, m) for n, m in zip(shape, a.shape, strict=True)
        ):
            raise self.fail(name, f"shape {a.shape}, expected {shape}")
        nan = np.isnan(a)
        if nan.any() and not np.all(np.asarray(nan_ok) | ~nan):
            raise self.fail(name, "contains NaN")
        with np.errstate(invalid="ignore"):
            bad = ~nan & ~(np.abs(a) <= bound)
        if bad.any():
            raise self.fail(name, f"value {a[bad].flat[0]!r} is not finite or above {bound}")
        return a

    def covariance(self, name: str, n: int, bound: float = 1e12) -> np.ndarray:
        """An n x n covariance: finite, bounded, non-negative diagonal."""
        p = self.array(name, (n, n), bound)
        if (np.diag(p) < 0).any():
            raise self.fail(name, "negative variance")
        return p
