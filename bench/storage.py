"""Storage figures on this machine: bytes per block and per hour, append_block cost.

`python -m gyrogate.bench.storage [--dir DIR] [--blocks N]` prints one JSON object. Use a
directory on the filesystem that matters (the SD card on the car): fsync cost is the
filesystem's, and on tmpfs synchronous=FULL costs nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from gyrogate.storage import BlockStore

FRAMES_PER_BLOCK = 40


def _filesystem(path: Path) -> str:
    best, fstype = "", "unknown"
    try:
        for line in Path("/proc/mounts").read_text().splitlines():
            _dev, mount, kind, *_ = line.split()
            if str(path).startswith(mount) and len(mount) > len(best):
                best, fstype = mount, kind
    except OSError:
        pass
    return fstype


def _written_bytes() -> int | None:
    try:
        for line in Path("/proc/self/io").read_text().splitlines():
            if line.startswith("write_bytes:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _blocks(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    # Random words: the worst case for size (real words compress no better in a blob).
    rng = np.random.default_rng(seed)
    t0 = time.time()
    return [
        (
            rng.integers(0, 1 << 16, size=(FRAMES_PER_BLOCK, 12), dtype=np.uint16),
            t0 + (i * FRAMES_PER_BLOCK + np.arange(FRAMES_PER_BLOCK)) / 240.0,
        )
        for i in range(n)
    ]


def _one(directory: Path, synchronous: str, n_blocks: int) -> dict:
    path = directory / f"bench-{synchronous.lower()}.db"
    for suffix in ("", "-wal", "-shm"):
        Path(str(path) + suffix).unlink(missing_ok=True)
    data = _blocks(n_blocks)
    store = BlockStore.open(path, synchronous=synchronous)
    store.checkpoint("TRUNCATE")
    empty_bytes = store.size().db_file_bytes
    written_before = _written_bytes()
    cost_us = []
    for words, t in data:
        start = time.perf_counter_ns()
        store.append_block(words, t)
        cost_us.append((time.perf_counter_ns() - start) / 1000.0)
    written_after = _written_bytes()
    store.checkpoint("TRUNCATE")
    size = store.size()
    store.close()
    for suffix in ("", "-wal", "-shm"):
        Path(str(path) + suffix).unlink(missing_ok=True)
    cost_us.sort()
    out = {
        "append_us_median": round(statistics.median(cost_us), 1),
        "append_us_p95": round(cost_us[int(0.95 * (len(cost_us) - 1))], 1),
        "append_us_max": round(cost_us[-1], 1),
        "stored_bytes_per_block": round((size.db_file_bytes - empty_bytes) / n_blocks, 1),
    }
    if written_before is not None and written_after is not None:
        out["disk_write_bytes_per_block"] = round((written_after - written_before) / n_blocks)
    return out


def run(directory: str | os.PathLike | None = None, blocks: int = 600) -> dict:
    """Measure synchronous=FULL and NORMAL; returns one flat dict of figures.

    directory: where the scratch databases go (default: a temporary directory).
    blocks: 40-frame blocks written per setting (600 = 100 s at 240 Hz).
    """
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        where = Path(tmp)
        full = _one(where, "FULL", blocks)
        normal = _one(where, "NORMAL", blocks)
        fstype = _filesystem(where.resolve())
    per_block = full["stored_bytes_per_block"]
    result = {
        "blocks": blocks,
        "frames_per_block": FRAMES_PER_BLOCK,
        "filesystem": fstype,
        "payload_bytes_per_block": FRAMES_PER_BLOCK * (12 * 2 + 8),
        "stored_bytes_per_block": per_block,
        "bytes_per_hour_240hz": round(per_block * 240.0 / FRAMES_PER_BLOCK * 3600),
        "bytes_per_hour_819hz": round(per_block * 819.2 / FRAMES_PER_BLOCK * 3600),
    }
    for name, figures in (("full", full), ("normal", normal)):
        for key, value in figures.items():
            if key != "stored_bytes_per_block":
                result[f"{key}_{name}"] = value
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gyrogate.bench.storage", description=__doc__)
    parser.add_argument("--dir", default=None, help="scratch directory (default: a temp dir)")
    parser.add_argument("--blocks", type=int, default=600, help="blocks per setting (600)")
    args = parser.parse_args(argv)
    print(json.dumps(run(args.dir, args.blocks)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
