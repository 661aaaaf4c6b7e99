"""Sensor and GPS health: what the blocks say about the devices, and when to re-probe.

Checked once per block (vectorised over its 40 frames, on the event loop), never per sample:
- unreadable frames: all-ones words (nothing drives MISO: unplugged, unpowered) or all-zeros
  (starting up, held in reset). A block with no readable frame marks the sensor lost;
- EA flags: a DIAG_STAT error is latched; the daemon then reads DIAG_STAT (which clears it)
  and reports its flags;
- ND clear on every frame of a block: the sensor stopped producing new samples.
Each condition is logged once when it starts (with its context) and once when it ends, shown
in status, and never stops the daemon. A lost sensor is re-probed after a capped exponential
backoff with jitter (Backoff), so a replugged sensor is found again within `reprobe_max_s`
and an absent one costs a probe every few seconds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gyrogate.drivers.adis16405 import registers as r
from gyrogate.log import get_logger

log = get_logger("gyrogate.daemon.health")

_ALL_ONES = 0xFFFF


@dataclass(slots=True)
class BlockCheck:
    frames: int
    unreadable: int
    all_ones: int
    alarm: int
    new_data: int


def check_block(words: np.ndarray) -> BlockCheck:
    """Counts of one (N, 12) block of raw burst words."""
    w = words
    first = w[:, 0]
    uniform = (w == first[:, None]).all(axis=1)
    ones = uniform & (first == _ALL_ONES)
    zeros = uniform & (first == 0)
    unreadable = ones | zeros
    alarm = ((w & r.FLAG_EA) != 0).any(axis=1) & ~unreadable
    nd = ((w[:, 1] & r.FLAG_ND) != 0) & ~unreadable
    return BlockCheck(
        len(w),
        int(np.count_nonzero(unreadable)),
        int(np.count_nonzero(ones)),
        int(np.count_nonzero(alarm)),
        int(np.count_nonzero(nd)),
    )


@dataclass(slots=True)
class SensorHealth:
    """The IMU's state for status: "ok", "lost" (no readable frame; being re-probed),
    "alarm" (EA set: a DIAG_STAT flag latched), "stale" (no new sample in a whole block)."""

    state: str = "starting"
    since_s: float = field(default_factory=time.time)
    unreadable_frames: int = 0
    alarm_frames: int = 0
    stale_blocks: int = 0
    outages: int = 0
    reprobes: int = 0
    recoveries: int = 0
    diag_flags: list[str] = field(default_factory=list)
    last_error: str | None = None
    last_error_s: float | None = None
    detail: str = ""

    def _set(self, state: str, detail: str = "") -> None:
        if state != self.state:
            self.since_s = time.time()
        self.state = state
        self.detail = detail

    def error(self, text: str) -> None:
        self.last_error = text
        self.last_error_s = time.time()

    def observe(self, c: BlockCheck, block_index: int) -> str | None:
        """Account for one block; returns "lost" when the sensor has just been lost (the
        caller starts re-probing), else None."""
        self.unreadable_frames += c.unreadable
        self.alarm_frames += c.alarm
        if self.state == "lost":
            return None
        if c.unreadable == c.frames:
            self.outages += 1
            what = "all ones: nothing drives MISO" if c.all_ones else "all zeros: starting up"
            self._set("lost", what)
            self.error(f"sensor lost ({what})")
            log.warning(
                "sensor.lost",
                block=block_index,
                meaning=what,
                note="re-probing with backoff; logged once per outage",
            )
            return "lost"
        if c.new_data == 0 and c.unreadable == 0:
            self.stale_blocks += 1
            if self.state != "stale":
                self._set("stale", "no new sample (ND clear) in a whole block")
                self.error("sensor stale: ND clear in a whole block")
                log.warning("sensor.stale", block=block_index, frames=c.frames)
            return None
        if c.alarm:
            if self.state != "alarm":
                self._set("alarm", "EA set")
                log.warning("sensor.alarm", block=block_index, frames=c.alarm)
            return None
        if self.state in ("stale", "alarm", "starting"):
            if self.state != "starting":
                log.info("sensor.ok", block=block_index, was=self.state)
            self._set("ok")
        return None

    def diag(self, flags: list[str]) -> None:
        """DIAG_STAT flags read after an EA; logged when they change."""
        if flags and flags != self.diag_flags:
            self.error("DIAG_STAT: " + ", ".join(flags))
            log.warning("sensor.diag_stat", flags=flags)
        self.diag_flags = flags

    def recovered(self, reconfigured: bool, outage_s: float) -> None:
        self.recoveries += 1
        self._set("ok")
        log.info(
            "sensor.recovered",
            reprobes=self.reprobes,
            outage_s=round(outage_s, 3),
            reconfigured=reconfigured,
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "since_s": self.since_s,
            "detail": self.detail,
            "unreadable_frames": self.unreadable_frames,
            "alarm_frames": self.alarm_frames,
            "stale_blocks": self.stale_blocks,
            "outages": self.outages,
            "reprobes": self.reprobes,
            "recoveries": self.recoveries,
            "diag_flags": self.diag_flags,
            "last_error": self.last_error,
        }


@dataclass(slots=True)
class GpsHealth:
    """The GPS's state for status: "starting", "ok" (fixes arriving, latest valid), "no_fix"
    (fixes arriving without a position), "silent" (no fix for gps_silence_s), "error"."""

    state: str = "starting"
    since_s: float = field(default_factory=time.time)
    fixes: int = 0
    valid_fixes: int = 0
    silences: int = 0
    reopens: int = 0
    late_fixes: int = 0
    last_fix: dict[str, Any] | None = None
    last_error: str | None = None

    def _set(self, state: str) -> None:
        if state != self.state:
            self.since_s = time.time()
            self.state = state

    def fix(self, valid: bool, summary: dict[str, Any]) -> None:
        self.fixes += 1
        self.valid_fixes += valid
        self.last_fix = summary
        new = "ok" if valid else "no_fix"
        if self.state == "silent":
            log.info("gps.recovered", silent_for_s=round(time.time() - self.since_s, 3))
        self._set(new)

    def silent(self, reason: str) -> None:
        if self.state != "silent":
            self.silences += 1
            self.last_error = reason
            log.warning("gps.silent", reason=reason, note="logged once per silence")
        self._set("silent")

    def as_dict(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "since_s": self.since_s,
            "fixes": self.fixes,
            "valid_fixes": self.valid_fixes,
            "silences": self.silences,
            "reopens": self.reopens,
            "late_fixes": self.late_fixes,
            "last_fix": self.last_fix,
            "last_error": self.last_error,
        }
