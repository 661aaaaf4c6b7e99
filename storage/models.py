"""Value types the block store hands out and takes in."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gyrogate.drivers.adis16405.settings import ImuSettings
from gyrogate.records import HeadingRecord


@dataclass(frozen=True, slots=True)
class ImuConfig:
    """The acquisition settings a block was recorded with (stored once per distinct value).

    rate_hz: poll rate of the acquisition loop, Hz. sample_rate_hz: the sensor's internal
    sample rate, Hz. gyro_range_dps: gyroscope range, deg/s (75, 150, 300). filter_taps:
    SENS_AVG Bartlett taps. mounting: car FRD axes as signed sensor axes, e.g. ("+x","+y","+z").
    """

    rate_hz: float
    sample_rate_hz: float
    gyro_range_dps: int
    filter_taps: int
    mounting: tuple[str, str, str]

    @classmethod
    def from_settings(cls, imu: ImuSettings) -> ImuConfig:
        """From the [imu] section."""
        return cls(
            float(imu.rate_hz),
            float(imu.sample_rate_hz),
            int(imu.gyro_range_dps),
            int(imu.filter_taps),
            _three(tuple(imu.mounting)),
        )

    def digest(self) -> str:
        text = (
            f"{self.rate_hz!r}|{self.sample_rate_hz!r}|{self.gyro_range_dps}|"
            f"{self.filter_taps}|{','.join(self.mounting)}"
        )
        return hashlib.sha256(text.encode()).hexdigest()


def _three(axes: tuple[str, ...]) -> tuple[str, str, str]:
    if len(axes) != 3:
        raise ValueError(f"mounting needs three axes, got {axes!r}")
    return axes[0], axes[1], axes[2]


@dataclass(frozen=True, slots=True)
class Block:
    """One stored block, checksum verified: words (N, 12) uint16 as read from the sensor's
    burst, t_s (N,) float64 UTC Unix seconds."""

    seq: int
    t_first_s: float
    t_last_s: float
    words: np.ndarray
    t_s: np.ndarray
    config_id: int | None

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass(frozen=True, slots=True)
class StorageSize:
    """Bytes on disk. db_file_bytes: the main file; wal_bytes: the write-ahead log;
    free_bytes: pages of the main file that are free for reuse; used_bytes = db_file_bytes -
    free_bytes + wal_bytes is what retention keeps under its bound."""

    db_file_bytes: int
    wal_bytes: int
    free_bytes: int

    @property
    def used_bytes(self) -> int:
        return self.db_file_bytes - self.free_bytes + self.wal_bytes

    @property
    def total_bytes(self) -> int:
        return self.db_file_bytes + self.wal_bytes


@dataclass(frozen=True, slots=True)
class OutboxEntry:
    """A heading record waiting for the uplink."""

    record: HeadingRecord
    enqueued_s: float
    attempts: int
    parked: bool
    last_attempt_s: float | None
    last_error: str | None

    @property
    def key(self) -> tuple[str, int]:
        return self.record.key


@dataclass(slots=True)
class StoreStats:
    """Counters since the store was opened, for `gyrogate status`."""

    blocks_written: int = 0
    blocks_evicted: int = 0
    records_evicted: int = 0
    fixes_evicted: int = 0
    full_events: int = 0
    corrupt_blocks: int = 0
    last_error: str | None = None
    last_error_s: float | None = None  # Unix time of last_error
    corrupt_seqs: list[int] = field(default_factory=list)
    # Stretches of rows a corrupt file would not give up ("blocks seq 277-282").
    unreadable: list[str] = field(default_factory=list)
    # Each time a corrupt database was set aside and a new one started: when, why, where
    # the old file went, what was carried over.
    recoveries: list[dict[str, Any]] = field(default_factory=list)
