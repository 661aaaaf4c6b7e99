"""A recording read back: stored raw blocks decoded to IMU samples, stored fixes to a series.

The daemon decodes every block with `frames_to_imu` before its estimator sees it, and
`load_recording` / `iter_recording` decode the stored blocks with the same function and the
configuration snapshot each block was recorded with (gyro range, mounting), so a replay from
raw sees exactly the samples the live run saw. Unreadable frames (all-ones or all-zeros
words: no sensor on the bus, or one starting up) are dropped in both places.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from gyrogate.drivers.adis16405.codec import decode_burst_vectors
from gyrogate.drivers.adis16405.mounting import Mounting
from gyrogate.records import GpsFix, GpsSeries, ImuSeries
from gyrogate.storage.blockstore import BlockStore
from gyrogate.storage.models import Block, ImuConfig

DB_NAME = "gyrogate.db"
DEFAULT_RANGE_DPS = 300
_IDENTITY = Mounting((0, 1, 2), (1, 1, 1))


def database_path(data_dir: str | os.PathLike[str]) -> Path:
    """The SQLite database of a data directory."""
    return Path(data_dir) / DB_NAME


def frames_to_imu(
    words: np.ndarray, t_s: np.ndarray, gyro_range_dps: int, mounting: Mounting
) -> tuple[ImuSeries, int]:
    """Decode raw burst words (N, 12) at times t_s (N,) to car-frame samples; returns the
    readable samples and how many frames were dropped as unreadable."""
    gyro, accel, mag, keep = decode_burst_vectors(
        words, gyro_range_dps, mounting.permutation, mounting.signs
    )
    dropped = int(len(keep) - np.count_nonzero(keep))
    if dropped == 0:
        return ImuSeries(np.asarray(t_s, float), gyro, accel, mag), 0
    return ImuSeries(np.asarray(t_s, float)[keep], gyro[keep], accel[keep], mag[keep]), dropped


def gps_series(items: Sequence[GpsFix]) -> GpsSeries:
    """Fixes (in time order) as a GpsSeries."""
    if not items:
        return GpsSeries.empty()

    def col(name: str) -> np.ndarray:
        return np.array([getattr(f, name) for f in items], dtype=float)

    return GpsSeries(
        col("t_unix_s"),
        col("lat_deg"),
        col("lon_deg"),
        col("speed_mps"),
        col("course_deg"),
        np.array([bool(f.valid) for f in items], dtype=bool),
    )


def _decoder(store: BlockStore) -> Callable[[Block], ImuSeries]:
    cache: dict[int | None, tuple[int, Mounting]] = {}

    def decode(block: Block) -> ImuSeries:
        cid = block.config_id
        if cid not in cache:
            if cid is None:
                cache[cid] = (DEFAULT_RANGE_DPS, _IDENTITY)
            else:
                cfg: ImuConfig = store.config(cid)
                cache[cid] = (int(cfg.gyro_range_dps), Mounting.parse(cfg.mounting))
        rng, mounting = cache[cid]
        return frames_to_imu(block.words, block.t_s, rng, mounting)[0]

    return decode


def iter_recording(store: BlockStore) -> Iterator[tuple[Block, ImuSeries]]:
    """Each stored (checksum-verified) block with its decoded readable samples, in seq
    order; blocks with no readable frame are skipped."""
    decode = _decoder(store)
    for block in store.iter_blocks():
        imu = decode(block)
        if len(imu):
            yield block, imu


def open_recording(where: str | os.PathLike[str]) -> BlockStore:
    """A data directory's database (or a database file), read-only (a running daemon may
    keep recording)."""
    path = Path(where)
    if path.is_dir() or not path.exists():
        path = database_path(where)
    if not path.exists():
        raise FileNotFoundError(f"no recording in {where}: {path} does not exist")
    return BlockStore.open(path, read_only=True)


def load_recording(
    where: str | os.PathLike[str], *, skipped: list[str] | None = None
) -> tuple[ImuSeries, GpsSeries]:
    """The whole recording of a data directory or database file: (IMU samples in the car's
    frame, UTC Unix s; GPS fixes). From a damaged file, every readable block and fix: what
    could not be read (unreadable rows, blocks failing their checksum) is appended to
    `skipped`."""
    with open_recording(where) as store:
        parts = [imu for _, imu in iter_recording(store)]
        fixes = store.fixes()
        if skipped is not None:
            skipped.extend(store.stats.unreadable)
            skipped.extend(f"block seq {seq}: checksum" for seq in store.stats.corrupt_seqs)
    if not parts:
        z3 = np.zeros((0, 3))
        imu = ImuSeries(np.zeros(0), z3, z3.copy(), z3.copy())
    else:
        imu = ImuSeries(
            np.concatenate([p.t_s for p in parts]),
            np.concatenate([p.gyro_dps for p in parts]),
            np.concatenate([p.accel_g for p in parts]),
            np.concatenate([p.mag_gauss for p in parts]),
        )
    return imu, gps_series(fixes)


def block_fix_windows(first_times: Sequence[float]) -> list[tuple[float, float]]:
    """[t_start, t_stop) of the fixes each block is given: from its first sample to the next
    block's first sample; the first block also takes earlier fixes, the last later ones.
    The daemon and the replay of a recording both use it."""
    n = len(first_times)
    out = []
    for i in range(n):
        lo = -math.inf if i == 0 else float(first_times[i])
        hi = math.inf if i == n - 1 else float(first_times[i + 1])
        out.append((lo, hi))
    return out
