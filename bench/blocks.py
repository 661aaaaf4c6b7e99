"""What one 40-frame block costs the daemon, part by part, on a drive's blocks.

The blocks are the ADIS16405 emulator's over a scenario's drive (its driver on a hand-stepped
clock, as tests/_edr_blocks.py reads them, so the same blocks every run), with the GPS fixes
that fell in each. They go through the daemon's per-block code as `SensorSupervisor` calls
it, each part timed apart with `time.process_time()` (CPU of this process, so another
process's work on the machine counts less than in a wall-clock figure):

- `decode`: `frames_to_imu` (raw words to the car frame, once per block for both users);
- `health`: `check_block` (unreadable, alarm and repeated frames);
- `estimator`: the fixes into the `Pipeline` and the block through it (the configured
  method, `[daemon]` and `[records]` as the daemon builds them), records included;
- `events`: the fixes and the block through `EdrComponent` (crash check, the recorder's
  ring, the driving-event detector);
- `storage`: `BlockStore.append_block`, one transaction with its fsync (the storage thread's
  work per block; the fixes' writes are left out), on `--dir`'s filesystem, in a pass over
  the blocks of its own after the others'.

Each figure is the total over the drive divided by its blocks, the least of `reps` runs
after one not counted (every run starts from fresh objects; the first also imports and
warms up): the run least disturbed by the rest of the machine.
What it leaves out is the asyncio hand-over and the thread switches around each block, which
`gyrogate bench realtime` measures with the rest.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gyrogate.daemon.acquisition import RawBlock
from gyrogate.daemon.edr_component import EdrComponent
from gyrogate.daemon.health import check_block
from gyrogate.daemon.pipeline import Pipeline
from gyrogate.daemon.record_policy import RecordSelector
from gyrogate.drivers.adis16405.device import Adis16405
from gyrogate.drivers.adis16405.mounting import Mounting
from gyrogate.estimator.api import EstimatorContext, make_estimator
from gyrogate.records import GpsFix
from gyrogate.sim.adis16405 import FakeSpiDev
from gyrogate.sim.clock import ManualClock
from gyrogate.sim.pulsed import PulsedImu
from gyrogate.sim.world import World
from gyrogate.storage import BlockStore
from gyrogate.storage.edr import EdrStore
from gyrogate.storage.recording import frames_to_imu

FRAMES = 40
PARTS = ("decode", "health", "estimator", "events", "storage")


@dataclasses.dataclass
class Drive:
    """The emulator's blocks of one drive, each with the fixes that fell in it."""

    blocks: list[RawBlock]
    fixes: list[list[GpsFix]]
    gyro_range_dps: int
    mounting: Mounting
    context: EstimatorContext


def drive_blocks(scenario: str, seconds: float, rate_hz: float, t_start_s: float = 30.0) -> Drive:
    """`seconds` of `scenario` from `t_start_s` as 40-frame blocks polled at rate_hz, the
    sensor configured as the daemon configures it by default."""
    from gyrogate.app.config import GatewaySettings

    imu_s = GatewaySettings().imu
    world = World.from_scenario(scenario)
    clock = ManualClock(t_start_s)
    spi = FakeSpiDev(0, 0, source=PulsedImu(world), clock=clock)
    spi.mode, spi.max_speed_hz = 3, 1_000_000
    imu = Adis16405(spi, mounting=world.scenario.imu.mounting)
    imu.configure(imu_s.sample_rate_hz, imu_s.filter_taps, imu_s.gyro_range_dps)
    gps = world.gps_source()
    t0_unix_s = world.scenario.gps.t0_unix_s
    next_fix_s = float(np.ceil(t_start_s))
    blocks: list[RawBlock] = []
    fixes: list[list[GpsFix]] = []
    while clock.now_s() < t_start_s + seconds:
        words = np.zeros((FRAMES, 12), dtype=np.uint16)
        t = np.zeros(FRAMES)
        got = []
        for row in range(FRAMES):
            clock.advance(1.0 / rate_hz)
            now = clock.now_s()
            imu.read_burst_into(words, row)
            t[row] = t0_unix_s + now
            if now >= next_fix_s:
                got.append(gps.fix(next_fix_s))
                next_fix_s += 1.0
        blocks.append(RawBlock(len(blocks), words, t - t0_unix_s, t, 0, rate_hz))
        fixes.append(got)
    context = EstimatorContext(
        declination_deg=world.declination_deg,
        mag_field_gauss=world.field_norm_gauss,
        mag_dip_deg=world.dip_deg,
    )
    return Drive(blocks, fixes, imu.config.gyro_range_dps, imu.mounting, context)


def _one_run(drive: Drive, directory: Path) -> dict[str, float]:
    """CPU seconds of each part over the whole drive, from fresh objects."""
    from gyrogate.app.config import GatewaySettings

    s = GatewaySettings()
    context = drive.context
    if not drive.mounting.identity and context.mounting_rpy_deg is None:
        context = dataclasses.replace(context, mounting_rpy_deg=(0.0, 0.0, 0.0))  # as the daemon
    pipeline = Pipeline(
        make_estimator(s.estimator.method, context),
        gyro_range_dps=drive.gyro_range_dps,
        mounting=drive.mounting,
        vehicle=s.vehicle.id,
        method=s.estimator.method,
        heading_interval_s=s.daemon.heading_interval_s,
        gps_hold_s=s.daemon.gps_hold_s,
        selector=RecordSelector(s.records),
    )

    def run_now(fn: Callable[..., Any], *args: Any) -> None:
        fn(*args)

    edr_store = EdrStore.open(directory / "edr.sqlite", s.edr)
    events = EdrComponent(
        vehicle=s.vehicle.id,
        gyro_range_dps=drive.gyro_range_dps,
        mounting=drive.mounting,
        run_in_storage=run_now,
        edr_settings=s.edr,
        event_settings=s.events,
        store=edr_store,
        heading_deg=lambda: pipeline.latest.heading_deg,
    )
    store = BlockStore.open(directory / "gyrogate.db", max_bytes=s.storage.max_bytes)
    cpu = dict.fromkeys(PARTS, 0.0)
    clock = time.process_time
    gyro_range = drive.gyro_range_dps
    try:
        for block, fixes in zip(drive.blocks, drive.fixes, strict=True):
            c0 = clock()
            for fix in fixes:
                pipeline.add_fix(fix)
            c1 = clock()
            for fix in fixes:
                events.add_fix(fix)
            c2 = clock()
            decoded = frames_to_imu(block.words, block.t_unix_s, gyro_range, drive.mounting)
            c3 = clock()
            check_block(block.words)
            c4 = clock()
            pipeline.add_block(block.words, block.t_unix_s, decoded)
            c5 = clock()
            events.add_block(block, decoded)
            c6 = clock()
            cpu["decode"] += c3 - c2
            cpu["health"] += c4 - c3
            cpu["estimator"] += (c1 - c0) + (c5 - c4)
            cpu["events"] += (c2 - c1) + (c6 - c5)
        # A pass of its own, as the storage thread is a thread of its own: between the event
        # loop's parts its fsyncs would leave them cold caches the daemon's loop does not see.
        c0 = clock()
        for block in drive.blocks:
            store.append_block(block.words, block.t_unix_s)
        cpu["storage"] = clock() - c0
    finally:
        store.close()
        edr_store.close()
    return cpu


def run_blocks_bench(
    scenario: str = "paper10",
    seconds: float = 120.0,
    rates_hz: tuple[float, ...] = (240.0, 819.2),
    reps: int = 5,
    directory: str | None = None,
) -> dict[str, Any]:
    """Per rate: microseconds of CPU per block of each part (the least of `reps` runs) and
    what the event loop's parts add up to (`event_loop`: all but storage)."""
    out: dict[str, Any] = {"bench": "blocks", "scenario": scenario, "seconds": seconds}
    out["reps"] = reps
    load0 = [round(x, 2) for x in os.getloadavg()]
    for rate_hz in rates_hz:
        drive = drive_blocks(scenario, seconds, rate_hz)
        best = dict.fromkeys(PARTS, float("inf"))
        for rep in range(reps + 1):
            with tempfile.TemporaryDirectory(dir=directory, prefix="gyrogate-bench-") as tmp:
                cpu = _one_run(drive, Path(tmp))
            if rep == 0:
                continue  # the first run imports and warms up what the later ones find ready
            for part, s in cpu.items():
                best[part] = min(best[part], s)
        n = len(drive.blocks)
        us = {part: round(1e6 * s / n, 1) for part, s in best.items()}
        us["event_loop"] = round(sum(v for k, v in us.items() if k != "storage"), 1)
        out[f"{rate_hz:g}"] = {"blocks": n, "us_per_block": us}
    # Other work on the machine slows even CPU time (caches, the other core's hyperthread).
    out["loadavg_before_after"] = [load0, [round(x, 2) for x in os.getloadavg()]]
    return out


def format_report(report: dict[str, Any]) -> str:
    lines = [
        f"{report['scenario']}, {report['seconds']:g} s a rate, CPU us per 40-frame block "
        f"(least of {report['reps']} runs):"
    ]
    for key, r in report.items():
        if isinstance(r, dict) and "us_per_block" in r:
            parts = ", ".join(f"{k} {v:.1f}" for k, v in r["us_per_block"].items())
            lines.append(f"  {key} Hz ({r['blocks']} blocks): {parts}")
    return "\n".join(lines)
