"""Columns sampled on a uniform time grid, read back by linear interpolation.

The simulated world computes every smooth quantity once on a grid; device emulators then ask
for single instants (`row`, a few microseconds) and the drive writer for whole arrays (`at`).
Times beyond the grid hold the last row (the car stays parked at the end of the drive).
"""

from __future__ import annotations

import numpy as np


class GridTable:
    def __init__(self, rate_hz: float, columns: dict[str, np.ndarray]) -> None:
        self.rate_hz = float(rate_hz)
        self.names = list(columns)
        self.index = {name: i for i, name in enumerate(self.names)}
        self.data = np.ascontiguousarray(np.column_stack([columns[n] for n in self.names]))
        self._last = len(self.data) - 1

    def __len__(self) -> int:
        return len(self.data)

    @property
    def duration_s(self) -> float:
        return self._last / self.rate_hz

    def row(self, t_s: float) -> np.ndarray:
        """All columns at one instant."""
        x = t_s * self.rate_hz
        if x <= 0.0:
            return self.data[0].copy()
        i = int(x)
        if i >= self._last:
            return self.data[self._last].copy()
        lo = self.data[i]
        return lo + (x - i) * (self.data[i + 1] - lo)

    def at(self, t_s: np.ndarray, names: list[str] | None = None) -> np.ndarray:
        """Columns (all, or `names` in that order) at many instants: shape (len(t_s), k)."""
        x = np.clip(np.asarray(t_s, dtype=float) * self.rate_hz, 0.0, self._last)
        i = np.minimum(x.astype(np.int64), max(self._last - 1, 0))
        f = (x - i)[:, None]
        cols = slice(None) if names is None else [self.index[n] for n in names]
        lo = self.data[i][:, cols]
        hi = self.data[np.minimum(i + 1, self._last)][:, cols]
        return lo + f * (hi - lo)

    def column(self, name: str, t_s: np.ndarray) -> np.ndarray:
        return self.at(t_s, [name])[:, 0]
