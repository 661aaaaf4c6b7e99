"""A text progress bar on stderr for long replays and reports.

On a terminal it redraws one line; elsewhere (journald, CI logs) it writes a line every
`every_fraction` of the work so logs stay short.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """total: units of work (e.g. IMU samples); label: what is running; width: bar characters;
    every_fraction: progress step between lines when not on a terminal; min_total: below this
    many units nothing is shown (short runs need no bar)."""

    def __init__(
        self,
        total: int,
        label: str = "",
        width: int = 30,
        stream: TextIO | None = None,
        every_fraction: float = 0.25,
        min_total: int = 50_000,
    ) -> None:
        self.total = max(1, int(total))
        self.label = label
        self.width = width
        self.stream = stream or sys.stderr
        self.every = every_fraction
        self.enabled = total >= min_total
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.done = 0
        self._last_step = -1
        self._t0 = time.monotonic()

    def advance(self, n: int) -> None:
        self.done = min(self.total, self.done + n)
        if not self.enabled:
            return
        frac = self.done / self.total
        if self.tty:
            filled = int(frac * self.width)
            bar = "#" * filled + "." * (self.width - filled)
            self.stream.write(f"\r{self.label} [{bar}] {100 * frac:5.1f}%")
            self.stream.flush()
        else:
            step = int(frac / self.every)
            if step != self._last_step:
                self._last_step = step
                self.stream.write(f"{self.label}: {100 * frac:.0f}%\n")
                self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            elapsed = time.monotonic() - self._t0
            self.stream.write(f"\r{self.label} done in {elapsed:.1f} s{' ' * self.width}\n")
            self.stream.flush()
