"""The configured-rate stream while the acquisition polls faster.

During the post-trigger part of a crash window the sensor is polled at its full 819.2 Hz
for the event data recorder (the host's clock paces the polls and the part has its own
oscillator, so now and then a sample is read twice, ND clear, or passes unread). The
recorder takes those blocks as they are; the database, the estimator and the health check
keep the configured rate, so the recording, its size and the estimator's cost do not change
with a crash: `NominalRate` keeps, of the fast polls, the first one in each period of the
configured rate, on the grid of the last poll read at that rate, and hands them on in blocks
of `block_frames`; the block a switch cut short and the rest kept at the switch back go with
their neighbours (a block is then up to twice `block_frames`, never a few frames). A kept
poll is a real burst, bit for bit, with its own time: what a poll at the configured rate
would have read, up to the phase within one sensor sample (1.22 ms at 819.2 Hz).
"""

from __future__ import annotations

import numpy as np

from gyrogate.daemon.acquisition import RawBlock


class NominalRate:
    """rate_hz: the configured poll rate; blocks read at it pass through unchanged."""

    def __init__(self, rate_hz: float, block_frames: int = 40) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.rate_hz = rate_hz
        self.block_frames = block_frames
        self.fast_blocks = 0  # blocks read faster than rate_hz
        self.fast_polls_left_out = 0
        self._anchor_s: float | None = None  # time (on t_mono_s) of the grid's bin 0
        self._last_bin = 0
        self._pending: list[RawBlock] = []  # kept polls not yet in a whole block
        self._pending_frames = 0

    def blocks(self, block: RawBlock) -> list[RawBlock]:
        """The configured-rate blocks to hand on now, in order."""
        if block.rate_hz == self.rate_hz:
            if len(block.t_mono_s):
                self._anchor_s = float(block.t_mono_s[-1])
                self._last_bin = 0
            if not self._pending_frames and len(block.t_mono_s) >= self.block_frames:
                return [block]
            # The block a switch cut short waits for what follows it, and what is kept of
            # the fast polls goes with the first block after them: a block of a few frames
            # would weigh as much as a whole one in the health check (one unreadable frame
            # in a block of one is a lost sensor).
            self._pending.append(block)
            self._pending_frames += len(block.t_mono_s)
            if len(block.t_mono_s) < self.block_frames:
                return []
            return [self._take(self._pending_frames)]
        self.fast_blocks += 1
        t = block.t_mono_s
        if not len(t):
            return []
        if self._anchor_s is None:
            # no poll at the configured rate yet: the first fast poll starts the grid
            self._anchor_s = float(t[0])
            self._last_bin = -1
        # a poll on a period's edge (to rounding) belongs to the period it starts
        bins = np.floor((t - self._anchor_s) * self.rate_hz + 1e-6).astype(np.int64)
        before = np.concatenate(([self._last_bin], bins[:-1]))
        keep = bins > before
        self._last_bin = max(self._last_bin, int(bins[-1]))
        self.fast_polls_left_out += int(len(t) - np.count_nonzero(keep))
        if keep.any():
            self._pending.append(
                RawBlock(
                    block.index,
                    block.words[keep],
                    t[keep],
                    block.t_unix_s[keep],
                    block.missed,
                    self.rate_hz,
                )
            )
            self._pending_frames += int(np.count_nonzero(keep))
        whole: list[RawBlock] = []
        while self._pending_frames >= self.block_frames:
            whole.append(self._take(self.block_frames))
        return whole

    def flush(self) -> list[RawBlock]:
        """What is kept but not yet handed on, as one block (at the stop)."""
        return [self._take(self._pending_frames)] if self._pending_frames else []

    def _take(self, frames: int) -> RawBlock:
        parts: list[RawBlock] = []
        got = 0
        while got < frames:
            head = self._pending[0]
            need = frames - got
            if len(head.t_mono_s) <= need:
                parts.append(self._pending.pop(0))
                got += len(head.t_mono_s)
                continue
            parts.append(_slice(head, 0, need))
            self._pending[0] = _slice(head, need, len(head.t_mono_s))
            got += need
        self._pending_frames -= frames
        return RawBlock(
            parts[-1].index,
            np.concatenate([p.words for p in parts]),
            np.concatenate([p.t_mono_s for p in parts]),
            np.concatenate([p.t_unix_s for p in parts]),
            sum(p.missed for p in parts),
            self.rate_hz,
        )


def _slice(b: RawBlock, start: int, stop: int) -> RawBlock:
    # the missed deadlines go with the first part, so they are counted once
    missed = b.missed if start == 0 else 0
    return RawBlock(
        b.index,
        b.words[start:stop],
        b.t_mono_s[start:stop],
        b.t_unix_s[start:stop],
        missed,
        b.rate_hz,
    )
