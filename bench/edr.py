"""What the event data recorder costs on this machine.

- `block_us`: EdrComponent.add_block per 40-frame block on the event loop (decode to the
  vehicle frame, crash check, ring, event detector), no trigger: what every block pays.
- `freeze_ms`: EdrStore.begin_window of a `pre_s` window (the ring and the trigger block, one
  transaction, fsynced): the time from the trigger to the pre-trigger window on the card.
- `post_block_ms`: EdrStore.append_post, one committed block.
- `window_bytes`: the raw window's size (`pre_blocks` + `post_blocks`).

The blocks are the ADIS16405 emulator's, at rest, at 240 Hz. fsync is the filesystem's: run
it with `--dir` on the filesystem that matters (the SD card on the car).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from gyrogate.daemon.edr_component import EdrComponent
from gyrogate.drivers.adis16405.device import Adis16405
from gyrogate.sim.adis16405 import FakeSpiDev
from gyrogate.sim.clock import ManualClock
from gyrogate.storage.edr import EdrSettings, EdrStore

FRAMES = 40
RATE_HZ = 240.0


class _Block:
    def __init__(self, words: np.ndarray, t_unix_s: np.ndarray) -> None:
        self.words, self.t_unix_s = words, t_unix_s


def resting_blocks(n: int, rate_hz: float = RATE_HZ) -> list[_Block]:
    """n 40-frame blocks (words, t_unix_s) of the ADIS16405 emulator level and at rest,
    read through the driver at rate_hz on a hand-stepped clock."""
    return resting_stretches([(n, rate_hz)])


def resting_stretches(stretches: list[tuple[int, float]]) -> list[_Block]:
    """resting_blocks for consecutive stretches of (blocks, poll rate Hz) on one clock: a
    rate switch as the daemon makes it for a window's post-trigger part."""
    clock = ManualClock(0.0)
    spi = FakeSpiDev(0, 0, clock=clock)
    spi.mode, spi.max_speed_hz = 3, 1_000_000
    imu = Adis16405(spi)
    out = []
    for n, rate_hz in stretches:
        for _ in range(n):
            words = np.zeros((FRAMES, 12), dtype=np.uint16)
            t = np.zeros(FRAMES)
            for row in range(FRAMES):
                clock.advance(1.0 / rate_hz)
                imu.read_burst_into(words, row)
                t[row] = 1_700_000_000.0 + clock.now_s()
            out.append(_Block(words, t))
    return out


def _quantiles(values_s: list[float], scale: float) -> dict[str, float]:
    v = sorted(values_s)
    return {
        "median": round(statistics.median(v) * scale, 3),
        "p99": round(v[min(len(v) - 1, int(0.99 * len(v)))] * scale, 3),
        "max": round(v[-1] * scale, 3),
    }


def run_edr_bench(directory: str | None = None, blocks: int = 600, windows: int = 5) -> dict:
    settings = EdrSettings()
    data = resting_blocks(blocks)
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        path = Path(tmp) / "gyrogate.db.edr.sqlite"
        store = EdrStore.open(path, settings)
        comp = EdrComponent(
            vehicle="car-001",
            gyro_range_dps=300,
            mounting=Adis16405(FakeSpiDev()).mounting,
            run_in_storage=lambda fn, *a: fn(*a),
            store=store,
        )
        per_block = []
        for b in data:
            t0 = time.perf_counter()
            comp.add_block(b)
            per_block.append(time.perf_counter() - t0)
        pre_blocks = int(np.ceil(settings.pre_s * RATE_HZ / FRAMES)) + 1
        window = [(b.words, b.t_unix_s) for b in data[:pre_blocks]]
        freeze, post = [], []
        for _ in range(windows):
            t0 = time.perf_counter()
            edr_id = store.begin_window(
                float(window[-1][1][0]),
                5.0,
                window,
                gyro_range_dps=300,
                mounting=["+x", "+y", "+z"],
            )
            freeze.append(time.perf_counter() - t0)
            for b in data[pre_blocks : pre_blocks + 30]:
                t0 = time.perf_counter()
                store.append_post(edr_id, b.words, b.t_unix_s)
                post.append(time.perf_counter() - t0)
        window_bytes = store.window(edr_id).bytes
        post_blocks = len(data[pre_blocks : pre_blocks + 30])
        store.close()
    report: dict[str, Any] = {
        "bench": "edr",
        "rate_hz": RATE_HZ,
        "frames_per_block": FRAMES,
        "blocks": blocks,
        "pre_s": settings.pre_s,
        "pre_blocks": pre_blocks,
        "windows": windows,
        "dir": directory or tempfile.gettempdir(),
        "block_us": _quantiles(per_block[10:], 1e6),  # the first blocks warm the caches
        "freeze_ms": _quantiles(freeze, 1e3),
        "post_block_ms": _quantiles(post, 1e3),
        "post_blocks": post_blocks,
        "window_bytes": window_bytes,
    }
    return report


def format_report(r: dict) -> str:
    b, f, p = r["block_us"], r["freeze_ms"], r["post_block_ms"]
    return (
        f"EDR at {r['rate_hz']:g} Hz, {r['frames_per_block']}-frame blocks ({r['dir']}):\n"
        f"  every block on the event loop: median {b['median']} us, p99 {b['p99']} us\n"
        f"  freezing {r['pre_s']:g} s ({r['pre_blocks']} blocks): median {f['median']} ms, "
        f"max {f['max']} ms\n"
        f"  one post-trigger block committed: median {p['median']} ms, p99 {p['p99']} ms"
    )
