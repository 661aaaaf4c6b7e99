"""Real-time benchmark: the daemon's own CPU and timing, beside the machine's floor.

For each rate the daemon runs in a child process of its own (`python -m
gyrogate.bench.realtime daemon RATE SECONDS`): the whole GatewayService (estimator, storage
thread with a transaction per block, status file, heading records) on the emulators at speed
1. The ADIS16405 emulator is in its precomputed mode (the register words of the coming run are
made before the service starts and served by sample index), so a burst costs it a few
microseconds; what it and the GPS emulator's threads cost is measured and reported apart:
- CPU per thread from /proc/self/task/<tid>/schedstat (nanoseconds on the CPU), threads
  named; the emulator's share is its threads (`gps-emu-*`) plus the time inside the ADIS16405
  emulator's transfers (time.thread_time around each, in the acquisition thread);
- `cpu_pct_daemon` is every other thread's time: what the daemon itself costs.
While the child measures, this process runs the bare loop (the acquisition thread's setup,
SCHED_FIFO when permitted, reading nothing and handing blocks to nobody) on the same
deadlines (the daemon's start and rate) over the same seconds: the host stalls the VM for
tens to hundreds of ms, and such stalls land in both at once.
"""

from __future__ import annotations

import asyncio
import gc
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

SETTLE_S = 2.0  # after the service is up, before the measured window
EMULATOR_THREADS = ("gyrogate-gps-emu", "gps-emu")  # name prefixes of the emulators' own threads
_CLK_TCK = os.sysconf("SC_CLK_TCK")


def _task_cpu_s(tid: int) -> float:
    """CPU seconds of one thread of this process (0.0 once it is gone)."""
    try:
        with open(f"/proc/self/task/{tid}/schedstat", encoding="ascii") as f:
            return int(f.read().split()[0]) * 1e-9
    except FileNotFoundError:
        return 0.0
    except (OSError, ValueError, IndexError):  # no schedstat in this kernel: ticks instead
        try:
            with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except FileNotFoundError:
            return 0.0
        return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def _threads_cpu_s() -> dict[str, float]:
    """CPU seconds by thread name (threads of one name summed)."""
    out: dict[str, float] = {}
    for t in threading.enumerate():
        if t.native_id is not None:
            out[t.name] = out.get(t.name, 0.0) + _task_cpu_s(t.native_id)
    return out


def _process_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


class _TimedTransfers:
    """Wraps the emulator's xfer2: the CPU time spent inside it, in the calling thread."""

    def __init__(self, xfer2: Any) -> None:
        self._xfer2 = xfer2
        self.cpu_s = 0.0
        self.calls = 0

    def __call__(self, *args: Any) -> list[int]:
        t0 = time.thread_time()
        rx = self._xfer2(*args)
        self.cpu_s += time.thread_time() - t0
        self.calls += 1
        return rx


class _GcPauses:
    """The collector's pauses, from gc.callbacks: it holds the GIL, so every thread of the
    daemon (acquisition too) waits them out."""

    def __init__(self) -> None:
        self._started: dict[int, float] = {}
        self.ms_by_generation: dict[int, list[float]] = {0: [], 1: [], 2: []}
        gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict[str, int]) -> None:
        tid = threading.get_ident()
        if phase == "start":
            self._started[tid] = time.perf_counter()
        elif (t0 := self._started.pop(tid, None)) is not None:
            self.ms_by_generation[info["generation"]].append((time.perf_counter() - t0) * 1e3)

    def reset(self) -> None:
        for pauses in self.ms_by_generation.values():
            pauses.clear()

    def result(self) -> dict[str, Any]:
        gc.callbacks.remove(self._callback)
        every = [ms for pauses in self.ms_by_generation.values() for ms in pauses]
        return {
            "gc_collections": {str(g): len(p) for g, p in self.ms_by_generation.items()},
            "gc_pause_max_ms": max(every, default=0.0),
            "gc_pause_total_ms": sum(every),
            "gc_pauses_over_10ms": sum(ms > 10.0 for ms in every),
        }


class _Window:
    """Counters of an AcquisitionStats at the start of a measured window."""

    def __init__(self, stats: Any) -> None:
        self.stats = stats
        self.polls, self.missed, self.late = stats.polls, stats.missed, stats.late
        self.lateness_n = stats.lateness.count
        self.gaps = {ms: getattr(stats, f"gaps_over_{ms}ms") for ms in (10, 50, 100)}
        # The longest gap is a running maximum: measured from here on.
        stats.longest_gap_s = 0.0

    def result(self, rate_hz: float, wall_s: float) -> dict[str, Any]:
        st = self.stats
        lat = st.lateness
        n = lat.count - self.lateness_n
        if lat.count > len(lat.window):
            raise RuntimeError("lateness window too small for the run")
        ring = lat.window[self.lateness_n : lat.count] * 1e3
        p50, p95, p99 = (
            (float(v) for v in np.percentile(ring, [50, 95, 99])) if n else [math.nan] * 3
        )
        polls, missed = st.polls - self.polls, st.missed - self.missed
        return {
            "rate_hz": rate_hz,
            "seconds": round(wall_s, 3),
            "samples": polls,
            "missed": missed,
            "missed_fraction": missed / max(1, polls + missed),
            "late": st.late - self.late,
            "lateness_p50_ms": p50,
            "lateness_p95_ms": p95,
            "lateness_p99_ms": p99,
            "lateness_max_ms": float(ring.max()) if n else math.nan,
            "longest_gap_ms": st.longest_gap_s * 1e3,
            **{
                f"gaps_over_{ms}ms": getattr(st, f"gaps_over_{ms}ms") - self.gaps[ms]
                for ms in (10, 50, 100)
            },
            "realtime": st.realtime,
        }


def bare_loop(
    rate_hz: float, seconds: float, start_s: float | None = None, realtime_priority: int = 20
) -> dict:
    """The acquisition thread doing no work for `seconds`, on the deadlines start_s + k /
    rate_hz (the first of them still ahead) when start_s is given."""
    from gyrogate.daemon.acquisition import AcquisitionThread

    if start_s is not None:
        ahead = time.monotonic() + 0.01
        start_s += math.ceil((ahead - start_s) * rate_hz) / rate_hz
    acq = AcquisitionThread(
        lambda words, row: time.monotonic(),
        lambda block: None,
        rate_hz=rate_hz,
        realtime_priority=realtime_priority,
        lateness_window=int(rate_hz * seconds) + 1024,
        start_s=start_s,
    )
    acq.start()
    tid = acq.native_id
    assert tid is not None
    window = _Window(acq.stats)
    cpu0, t0 = _task_cpu_s(tid), time.monotonic()
    time.sleep(seconds)
    cpu = _task_cpu_s(tid) - cpu0
    wall = time.monotonic() - t0
    acq.stop()
    out = window.result(rate_hz, wall)
    out["cpu_percent"] = 100.0 * cpu / wall
    return out


def daemon_run(rate_hz: float, seconds: float, scenario: str = "paper10") -> dict:
    """The whole service on the emulators at speed 1 for `seconds`; prints the deadlines'
    start ({"start_s": ...}) as the measured window begins."""
    from dataclasses import replace

    from gyrogate.app.config import GatewaySettings
    from gyrogate.app.sim_devices import open_sim_devices
    from gyrogate.daemon.sdnotify import Notifier
    from gyrogate.daemon.service import GatewayService
    from gyrogate.log import configure_logging

    configure_logging("warning")
    gc_pauses = _GcPauses()
    s = GatewaySettings()
    s = replace(s, imu=replace(s.imu, rate_hz=rate_hz))
    dev = open_sim_devices(s, scenario, speed=1.0, start_s=30.0)
    spi = dev.extra["spi"]
    t0 = time.monotonic()
    # Making the table takes a fraction of the time it covers (~15 % on this machine): it
    # covers that and the run; emulator_table_lasted says whether it did.
    table_s = 1.5 * (SETTLE_S + seconds) + 30.0
    spi.precompute(table_s)
    precompute_s = time.monotonic() - t0
    timed = _TimedTransfers(spi.xfer2)
    spi.xfer2 = timed  # the driver's reader takes the bus's xfer2 when the service starts
    with tempfile.TemporaryDirectory(prefix="gyrogate-bench-") as tmp:
        data = Path(tmp)
        svc = GatewayService(
            s,
            lambda: dev,
            data_dir=data,
            run_dir=data,
            notifier=Notifier(""),
            mode="sim",
            lateness_window=int(rate_hz * (seconds + SETTLE_S + 30.0)) + 1024,
        )

        async def main() -> dict:
            async with svc:
                await svc.sleep(SETTLE_S)
                # Live pages after a checkpoint: what the recording keeps, without the WAL's
                # transient few MiB (it is truncated back at each checkpoint).
                base = await svc.in_storage(_live_bytes, svc.store)
                assert svc.acq is not None
                print(json.dumps({"start_s": svc.acq.start_s}), flush=True)
                window = _Window(svc.acq.stats)
                gc_pauses.reset()
                threads0, emu0, proc0 = _threads_cpu_s(), timed.cpu_s, _process_cpu_s()
                calls0, t0 = timed.calls, time.monotonic()
                await svc.sleep(seconds)
                wall = time.monotonic() - t0
                threads1, emu1, proc1 = _threads_cpu_s(), timed.cpu_s, _process_cpu_s()
                calls = timed.calls - calls0
                out = window.result(rate_hz, wall)
                used = await svc.in_storage(_live_bytes, svc.store)
                lasted = (spi.precomputed_until_s or -math.inf) > spi.clock.now_s()
            threads = {k: v - threads0.get(k, 0.0) for k, v in threads1.items()}
            emu_threads = sum(v for k, v in threads.items() if k.startswith(EMULATOR_THREADS))
            emu_adis = emu1 - emu0
            own = sum(threads.values()) - emu_threads - emu_adis
            out["cpu_pct_daemon"] = 100.0 * own / wall
            out["cpu_pct_emulator"] = 100.0 * (emu_threads + emu_adis) / wall
            out["cpu_percent"] = 100.0 * (proc1 - proc0) / wall
            out["threads_cpu_pct"] = {k: round(100.0 * v / wall, 3) for k, v in threads.items()}
            out["emulator_us_per_transfer"] = 1e6 * emu_adis / max(1, calls)
            out["emulator_table_s"] = table_s
            out["emulator_table_lasted"] = lasted
            out["precompute_s"] = round(precompute_s, 3)
            out["storage_bytes_per_hour"] = (used - base) / wall * 3600.0
            out["estimated_samples"] = svc.pipeline.samples if svc.pipeline else 0
            out["records"] = svc.records_written
            out["max_rss_kib"] = _max_rss_kib()
            out.update(gc_pauses.result())
            return out

        return asyncio.run(main())


def _live_bytes(store) -> int:
    store.checkpoint("TRUNCATE")
    return store.size().used_bytes


def _max_rss_kib() -> int:
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def _loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def run_realtime(rate_hz: float, seconds: float, bare_seconds: float | None = None) -> dict:
    """The daemon in a child process and, at the same time, the bare loop here on the same
    deadlines (`bare_seconds`, default the whole run); the daemon's figures with the bare
    loop's beside them (`bare_*`)."""
    cmd = [sys.executable, "-m", "gyrogate.bench.realtime", "daemon", str(rate_hz), str(seconds)]
    load0 = _loadavg()
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
        assert proc.stdout is not None
        first = proc.stdout.readline()
        if not first.startswith("{"):
            proc.kill()
            proc.wait()
            err.seek(0)
            raise RuntimeError(f"daemon run failed ({proc.returncode}): {err.read()[-2000:]}")
        start_s = json.loads(first)["start_s"]
        bare = bare_loop(rate_hz, min(seconds, bare_seconds or seconds), start_s)
        rest, _ = proc.communicate(timeout=seconds + 120)
        lines = [ln for ln in rest.splitlines() if ln.startswith("{")]
        if proc.returncode != 0 or not lines:
            err.seek(0)
            raise RuntimeError(f"daemon run failed ({proc.returncode}): {err.read()[-2000:]}")
    out = json.loads(lines[-1])
    out.update(
        {f"bare_{k}": v for k, v in bare.items() if k not in ("rate_hz", "realtime", "samples")}
    )
    out["loadavg_before_after"] = [load0, _loadavg()]
    return out


def main(argv: list[str]) -> int:
    kind, rate, seconds = argv[0], float(argv[1]), float(argv[2])
    runs = {"bare": bare_loop, "daemon": daemon_run}
    result = runs[kind](rate, seconds)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
