"""Real-time benchmark: the daemon on the emulators in real time, beside the machine's floor.

Each measurement runs in a child process of its own (`python -m gyrogate.bench.realtime
bare|daemon RATE SECONDS`), so CPU time (os.times of that process: every thread, the
emulators' included) and scheduling are those of one daemon process:
- bare: the acquisition thread with the same setup (switch interval, SCHED_FIFO when
  permitted, absolute deadlines) reading nothing and handing blocks to nobody;
- daemon: the whole GatewayService on FakeSpiDev + the GPS emulator at speed 1 (estimator,
  storage thread with a transaction per block, status file, heading records).
The bare loop runs right before and right after the daemon; its figures are the floor that
host stalls impose (a register-only sensor cannot be read while the VM is stopped).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def _lateness(stats, rate_hz: float, seconds: float, wall_s: float) -> dict[str, Any]:
    lat = stats.lateness
    n = min(lat.count, len(lat._ring))
    ring = lat._ring[:n] * 1e3
    p50, p95, p99 = (float(v) for v in np.percentile(ring, [50, 95, 99])) if n else [math.nan] * 3
    polls, missed = stats.polls, stats.missed
    return {
        "rate_hz": rate_hz,
        "seconds": round(wall_s, 3),
        "samples": polls,
        "missed": missed,
        "missed_fraction": missed / max(1, polls + missed),
        "late": stats.late,
        "lateness_p50_ms": p50,
        "lateness_p95_ms": p95,
        "lateness_p99_ms": p99,
        "lateness_max_ms": float(ring.max()) if n else math.nan,
        "longest_gap_ms": stats.longest_gap_s * 1e3,
        "gaps_over_10ms": stats.gaps_over_10ms,
        "gaps_over_50ms": stats.gaps_over_50ms,
        "gaps_over_100ms": stats.gaps_over_100ms,
        "realtime": stats.realtime,
    }


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def bare_loop(rate_hz: float, seconds: float, realtime_priority: int | None = 20) -> dict:
    """The acquisition thread doing no work, for `seconds`."""
    from gyrogate.daemon.acquisition import AcquisitionThread

    acq = AcquisitionThread(
        lambda words, row: time.monotonic(),
        lambda block: None,
        rate_hz=rate_hz,
        realtime_priority=realtime_priority,
        lateness_window=int(rate_hz * seconds) + 1024,
    )
    cpu0, t0 = _cpu_s(), time.monotonic()
    acq.start()
    time.sleep(seconds)
    acq.stop()
    wall = time.monotonic() - t0
    out = _lateness(acq.stats, rate_hz, seconds, wall)
    out["cpu_percent"] = 100.0 * (_cpu_s() - cpu0) / wall
    return out


def emulator_loop(rate_hz: float, seconds: float, scenario: str = "paper10") -> dict:
    """The acquisition thread reading the emulated sensor through the driver, nothing else:
    what the emulator itself costs (on the car this is a 26-byte SPI transfer)."""
    from gyrogate.app.config import GatewaySettings
    from gyrogate.app.sim_devices import open_sim_devices
    from gyrogate.daemon.acquisition import AcquisitionThread

    dev = open_sim_devices(GatewaySettings(), scenario, speed=1.0, start_s=30.0)
    try:
        dev.imu.configure()
        acq = AcquisitionThread(
            dev.imu.read_burst_into,
            lambda block: None,
            rate_hz=rate_hz,
            lateness_window=int(rate_hz * seconds) + 1024,
        )
        cpu0, t0 = _cpu_s(), time.monotonic()
        acq.start()
        time.sleep(seconds)
        acq.stop()
        wall = time.monotonic() - t0
        out = _lateness(acq.stats, rate_hz, seconds, wall)
        out["cpu_percent"] = 100.0 * (_cpu_s() - cpu0) / wall
    finally:
        dev.close()
    return out


def daemon_run(rate_hz: float, seconds: float, scenario: str = "paper10") -> dict:
    """The whole service on the emulators at speed 1 for `seconds`."""
    from dataclasses import replace

    from gyrogate.app.config import GatewaySettings
    from gyrogate.app.sim_devices import open_sim_devices
    from gyrogate.daemon.sdnotify import Notifier
    from gyrogate.daemon.service import GatewayService
    from gyrogate.log import configure_logging

    configure_logging("warning")
    s = GatewaySettings()
    s = replace(s, imu=replace(s.imu, rate_hz=rate_hz))
    with tempfile.TemporaryDirectory(prefix="gyrogate-bench-") as tmp:
        data = Path(tmp)
        svc = GatewayService(
            s,
            lambda: open_sim_devices(s, scenario, speed=1.0, start_s=30.0),
            data_dir=data,
            run_dir=data,
            notifier=Notifier(""),
            mode="sim",
            lateness_window=int(rate_hz * seconds) + 1024,
        )

        async def main() -> dict:
            async with svc:
                # Live pages after a checkpoint: what the recording keeps, without the WAL's
                # transient few MiB (it is truncated back at each checkpoint).
                base = await svc.in_storage(_live_bytes, svc.store)
                cpu0, t0 = _cpu_s(), time.monotonic()
                await svc.sleep(seconds)
                wall = time.monotonic() - t0
                cpu = _cpu_s() - cpu0
                st = svc.acq.stats
                out = _lateness(st, rate_hz, seconds, wall)
                used = await svc.in_storage(_live_bytes, svc.store)
            out["cpu_percent"] = 100.0 * cpu / wall
            out["storage_bytes_per_hour"] = (used - base) / wall * 3600.0
            out["estimated_samples"] = svc.pipeline.samples if svc.pipeline else 0
            out["records"] = svc.records_written
            out["max_rss_kib"] = _max_rss_kib()
            return out

        return asyncio.run(main())


def _live_bytes(store) -> int:
    store.checkpoint("TRUNCATE")
    return store.size().used_bytes


def _max_rss_kib() -> int:
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def _child(kind: str, rate_hz: float, seconds: float) -> dict:
    cmd = [sys.executable, "-m", "gyrogate.bench.realtime", kind, str(rate_hz), str(seconds)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 60, check=False)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{kind} run failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return json.loads(lines[-1])


def run_realtime(rate_hz: float, seconds: float, bare_seconds: float | None = None) -> dict:
    """Bare loop, daemon, bare loop; the daemon's figures with the floor beside them."""
    bare_s = min(seconds, 60.0) if bare_seconds is None else bare_seconds
    before = _child("bare", rate_hz, bare_s)
    daemon = _child("daemon", rate_hz, seconds)
    after = _child("bare", rate_hz, bare_s)
    n = before["samples"] + before["missed"] + after["samples"] + after["missed"]
    bare_missed = (before["missed"] + after["missed"]) / max(1, n)
    out = dict(daemon)
    out.update(
        bare_missed_fraction=bare_missed,
        bare_lateness_p50_ms=0.5 * (before["lateness_p50_ms"] + after["lateness_p50_ms"]),
        bare_lateness_p95_ms=0.5 * (before["lateness_p95_ms"] + after["lateness_p95_ms"]),
        bare_lateness_p99_ms=0.5 * (before["lateness_p99_ms"] + after["lateness_p99_ms"]),
        bare_lateness_max_ms=max(before["lateness_max_ms"], after["lateness_max_ms"]),
        bare_cpu_percent=0.5 * (before["cpu_percent"] + after["cpu_percent"]),
        bare_longest_gap_ms=max(before["longest_gap_ms"], after["longest_gap_ms"]),
        **{
            f"bare_gaps_over_{ms}ms": before[f"gaps_over_{ms}ms"] + after[f"gaps_over_{ms}ms"]
            for ms in (10, 50, 100)
        },
        bare_before=before,
        bare_after=after,
    )
    return out


def main(argv: list[str]) -> int:
    kind, rate, seconds = argv[0], float(argv[1]), float(argv[2])
    runs = {"bare": bare_loop, "emulator": emulator_loop, "daemon": daemon_run}
    result = runs[kind](rate, seconds)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
