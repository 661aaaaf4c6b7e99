"""The gateway service: devices -> acquisition thread -> event loop -> storage + estimator.

`GatewayService` is an async context manager. Entering it opens the store, the devices,
probes and configures the sensor (retrying with backoff: a missing sensor delays READY, it
never ends the daemon), restores the estimator's state, starts the acquisition thread and a
TaskGroup of named tasks:

- blocks: takes each 40-frame block from the acquisition thread, checks sensor health, queues
  it for the storage thread (one transaction per block) and runs the pipeline (estimator,
  heading records);
- records: writes the heading records (each enqueued in the outbox, for the uplink);
- gps: reads fixes (GpsReceiver.fixes on the event loop), stores them, feeds the pipeline;
  reports a silent GPS and reopens a failed port with backoff;
- reprobe: while the sensor is lost, re-probes it with capped exponential backoff;
- status: publishes status.json and systemd's STATUS= line;
- state: saves the estimator's learned state;
- watchdog: WATCHDOG=1 while samples flow (the acquisition polls and blocks are consumed);
- deadline: ends the run after duration_s of sensor time, when asked.

All SQLite work happens in one storage thread (a single-worker executor), off the event loop
and off the acquisition thread. Every wait has a timeout. Leaving the context (request_stop:
SIGTERM, SIGINT, the duration) stops the acquisition (the partial block is handed on),
drains the blocks, estimates the last one, waits for the storage thread, saves the
estimator's state and closes everything, within a few seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import json
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gyrogate.config import GatewaySettings
from gyrogate.daemon.acquisition import AcquisitionThread, RawBlock
from gyrogate.daemon.devices import Devices
from gyrogate.daemon.health import Backoff, GpsHealth, SensorHealth, check_block
from gyrogate.daemon.pipeline import Pipeline
from gyrogate.daemon.sdnotify import Notifier, watchdog_interval_s
from gyrogate.daemon.status import status_line, write_atomic, write_status
from gyrogate.daemon.threads import GuardedStore, IoExecutor, StorageExecutor
from gyrogate.estimator.api import InvalidStateError, make_estimator
from gyrogate.log import RepeatLimiter, configure_logging, get_logger
from gyrogate.records import GpsFix, HeadingRecord
from gyrogate.secrets import redact_mapping
from gyrogate.storage import BlockStore, ImuConfig, StorageError
from gyrogate.storage.recording import database_path

log = get_logger("gyrogate.daemon")

STATE_NAME = "estimator-state.json"
STATE_VERSION = 1
MAX_STORAGE_BACKLOG = 4096  # blocks (~11 min at 240 Hz) queued for a stuck storage thread
MAX_UNSTORED_RECORDS = 3600  # heading records kept in memory while writes fail (1 h at 1 s)
_STOP_STEP_TIMEOUT_S = 2.0
# From a stop request to the exit, everything included: under systemd's TimeoutStopSec=10s
# (systemd/gyrogate.service), with room for the interpreter's own exit.
STOP_BUDGET_S = 6.5
# Filesystem slack on top of a file's size, for a write-and-rename beside the database.
_FILE_SLACK_BYTES = 8192


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


class _CallOnce:
    """A call queued for the storage thread that can be called off until it starts: a
    record whose write never started may be tried again without being stored twice."""

    def __init__(self, fn: Callable, *args: Any) -> None:
        self._fn, self._args = fn, args
        self._lock = threading.Lock()
        self._state = "queued"

    def __call__(self) -> Any:
        with self._lock:
            if self._state == "called_off":
                raise StorageError("called off before it started")
            self._state = "running"
        return self._fn(*self._args)

    def call_off(self) -> bool:
        """True when it had not started (and now never will); False when it ran or runs."""
        with self._lock:
            if self._state == "queued":
                self._state = "called_off"
            return self._state == "called_off"


class GatewayService:
    """settings: GatewaySettings. open_devices: returns the Devices to run on (car or sim).
    data_dir: database and estimator state. run_dir: where status.json goes.
    config_path: reread on SIGHUP (None: nothing to reload). duration_s: stop after this
    much sensor time (None: run until stopped). store_options: extra BlockStore.open keyword
    arguments (e.g. max_page_count). notifier: systemd notify (default: $NOTIFY_SOCKET)."""

    def __init__(
        self,
        settings: GatewaySettings,
        open_devices: Callable[[], Devices],
        *,
        data_dir: str | os.PathLike,
        run_dir: str | os.PathLike,
        config_path: str | os.PathLike | None = None,
        duration_s: float | None = None,
        store_options: dict[str, Any] | None = None,
        notifier: Notifier | None = None,
        mode: str = "car",
        lateness_window: int = 4096,
        drain_s: float = 0.0,
        declination_from_wmm: bool | None = None,
    ) -> None:
        self.settings = settings
        self._open_devices = open_devices
        self.data_dir = Path(data_dir)
        self.run_dir = Path(run_dir)
        self.config_path = Path(config_path) if config_path else None
        self.duration_s = duration_s
        self.store_options = dict(store_options or {})
        self.notifier = notifier or Notifier()
        self.mode = mode
        self.lateness_window = lateness_window
        self.drain_s = drain_s
        # Unset declination: the WMM's (the car); in --sim the scenario's unless asked.
        self.declination_from_wmm = (
            settings.estimator.declination_deg is None
            if declination_from_wmm is None
            else declination_from_wmm
        )
        self.uplink: Any = None
        self.gpsd: Any = None
        self._uplink_error: str | None = None
        self._mag_cal: tuple[list[float], list[list[float]]] | None = None
        self.declination: dict[str, Any] = {"declination_deg": None, "source": None}
        self._wmm_pending = False
        self._duration_reached = False
        self._draining = False
        self._drain_abort = asyncio.Event()
        self.sensor = SensorHealth()
        self.gps = GpsHealth()
        self.errors: deque[dict[str, Any]] = deque(maxlen=20)
        self.store: BlockStore | GuardedStore | None = None
        self.store_guard: GuardedStore | None = None
        self.devices: Devices | None = None
        self.pipeline: Pipeline | None = None
        self.acq: AcquisitionThread | None = None
        self._storage = StorageExecutor(lambda: self._stop_deadline)
        self._io = IoExecutor()
        self._stop = asyncio.Event()
        self._blocks: asyncio.Queue[RawBlock | None] = asyncio.Queue()
        self._records: asyncio.Queue[HeadingRecord | None] = asyncio.Queue()
        self._tg: asyncio.TaskGroup | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reprobe_task: asyncio.Task | None = None
        self._gps_task: asyncio.Task | None = None
        self._startup_task: asyncio.Task | None = None
        self._storage_backlog = 0
        self._storage_dropped = 0
        self._last_seq: int | None = None
        self._records_written = 0
        self._records_failed = 0
        self._records_lost = 0
        # Records whose write failed, oldest first, tried again before the next one.
        self._unstored: deque[HeadingRecord] = deque(maxlen=MAX_UNSTORED_RECORDS)
        self._last_block_mono = time.monotonic()
        self._blocks_seen = 0
        self._started_unix = time.time()
        self._started_mono = time.monotonic()
        self._sensor_t0 = math.nan
        self._rate_window: deque[tuple[float, int]] = deque(maxlen=16)
        self._last_diag_mono = -math.inf
        self._ready = False
        self._outbox = 0
        self._parked: tuple[int, list[tuple[str, int]]] = (0, [])
        self._storage_size: dict[str, Any] = {}
        self._gps_receiver = None
        self._uplink_running = False
        self._context: Any = None
        self.state_restore: dict[str, Any] = {"restored": False}
        self._limiter = RepeatLimiter(log)
        self._stop_deadline: float | None = None
        self._pending_blocks: set[asyncio.Future] = set()
        self._recoveries_seen = 0
        self.estimator_errors = 0
        self.exit_code = 0

    # -- life cycle -------------------------------------------------------------------

    async def __aenter__(self) -> GatewayService:
        self._loop = asyncio.get_running_loop()
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        try:
            await self._open()
        except BaseException:
            await self._close_resources()
            raise
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        # The sensor starts in a task of its own: an absent IMU delays READY=1 while status,
        # the GPS and (later) the uplink run.
        self._startup_task = self._tg.create_task(self._start_sensor(), name="startup")
        tasks = {
            "blocks": self._blocks_task(),
            "records": self._records_task(),
            "status": self._status_task(),
            "state": self._state_task(),
            "watchdog": self._watchdog_task(),
        }
        if self.duration_s is not None:
            tasks["deadline"] = self._deadline_task()
        if self.uplink is not None:
            tasks["uplink"] = self._uplink_task()
        for name, coro in tasks.items():
            self._tg.create_task(coro, name=name)
        self._gps_task = self._tg.create_task(self._gps_loop(), name="gps")
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.request_stop()
        try:
            await self._stop_acquisition()
            assert self._tg is not None
            await self._tg.__aexit__(None, None, None)
        finally:
            await self._finish()

    def request_stop(self) -> None:
        """Ask the service to stop (signal handlers, the duration, tests). While the outbox
        drains after the duration (drain_s), a stop request ends the drain."""
        now = time.monotonic()
        if self._stop_deadline is None:
            # One deadline for the whole stop; after the duration the drain comes on top.
            drain_s = self.drain_s if self._duration_reached and self.uplink is not None else 0
            self._stop_deadline = now + STOP_BUDGET_S + drain_s
            log.info("daemon.stopping", budget_s=STOP_BUDGET_S + drain_s)
        elif self._draining:
            self._stop_deadline = min(self._stop_deadline, now + STOP_BUDGET_S)
        if self._draining:
            self._drain_abort.set()
        self._stop.set()

    def _bounded_s(self, timeout_s: float, keep_s: float = 0.0) -> float:
        """timeout_s, or less once stopping: what is left to the stop deadline after keep_s
        for the steps that follow (at least a moment, so a step can still finish)."""
        if self._stop_deadline is None:
            return timeout_s
        return min(timeout_s, max(0.05, self._stop_deadline - keep_s - time.monotonic()))

    async def wait_stopped(self) -> None:
        await self._stop.wait()

    def install_signal_handlers(self) -> None:
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, self.request_stop)
        loop.add_signal_handler(signal.SIGINT, self.request_stop)
        loop.add_signal_handler(signal.SIGHUP, self.reload)

    async def _in_storage(
        self, fn: Callable, *args: Any, timeout_s: float = 10.0, keep_s: float = 2.5
    ) -> Any:
        """fn(*args) in the storage thread; once stopping, bounded by the stop deadline less
        keep_s (the state, the status and the closing come after)."""
        return await self._storage.call(fn, *args, timeout_s=timeout_s, keep_s=keep_s)

    in_storage = _in_storage

    async def _open(self) -> None:
        s = self.settings
        # A corrupt card must not stop the recording (nor loop under Restart=): the file is
        # set aside and a new database started, at open and while running.
        opts = {"max_bytes": s.storage.max_bytes, "on_corrupt": "recover", **self.store_options}
        self.store = GuardedStore(
            await self._in_storage(
                lambda: BlockStore.open(database_path(self.data_dir), **opts), timeout_s=30.0
            )
        )
        self.store_guard = self.store  # kept after the close: what the thread check counted
        self._last_seq = self.store.next_block_seq - 1
        if s.estimator.mag_cal_file:
            from gyrogate.magcal_file import load_mag_calibration

            self._mag_cal = load_mag_calibration(s.estimator.mag_cal_file)
            log.info(
                "magcal.loaded", path=s.estimator.mag_cal_file, hard_iron_gauss=self._mag_cal[0]
            )
        if s.uplink.enabled:
            from gyrogate.uplink.service import UplinkService

            # The secret specs are read here, once: a bad one ends the start (exit 2).
            self.uplink = UplinkService(
                self.store,
                s.uplink,
                s.vehicle.id,
                secret_specs=True,
                in_storage=self._in_storage,
                restart_backoff=lambda: Backoff(1.0, 30.0),
            )
        self.devices = await self._io.run(self._open_devices, timeout_s=30.0)
        log.info("daemon.devices", devices=self.devices.description, data_dir=str(self.data_dir))
        if s.gpsd.enabled:
            from gyrogate.gpsd_server import GpsdServer

            self.gpsd = GpsdServer.from_settings(s.gpsd, self.devices.gps_port)
            await self.gpsd.start()

    async def _start_sensor(self) -> None:
        s = self.settings
        dev = self.devices
        await self._probe_until_ok()
        if self._stop.is_set():
            return
        imu = dev.imu
        cfg = ImuConfig(
            s.imu.rate_hz,
            imu.config.sample_rate_hz,
            imu.config.gyro_range_dps,
            imu.config.filter_taps,
            tuple(imu.mounting.axes()),
        )
        await self._in_storage(self.store.set_config, cfg)
        method = s.estimator.method
        context = await self._declination_context(dev.context)
        est = make_estimator(method, context)
        if not self._restore_state(est, method):
            est = make_estimator(method, context)
        self._keep_room_for("estimator state", self._state_path())
        self.pipeline = Pipeline(
            est,
            gyro_range_dps=imu.config.gyro_range_dps,
            mounting=imu.mounting,
            vehicle=s.vehicle.id,
            method=method,
            heading_interval_s=s.daemon.heading_interval_s,
            gps_hold_s=s.daemon.gps_hold_s,
            mag_cal=self._mag_cal,
        )
        self._context = context
        loop = self._loop
        assert loop is not None

        def hand_on(block: RawBlock) -> None:
            # Called in the acquisition thread: only hand the block to the loop.
            with contextlib.suppress(RuntimeError):  # the loop is already closed
                loop.call_soon_threadsafe(self._blocks.put_nowait, block)

        prio = s.daemon.realtime_priority or None
        self.acq = AcquisitionThread(
            imu.read_burst_into,
            hand_on,
            rate_hz=s.imu.rate_hz,
            realtime_priority=prio,
            time_origin=dev.time_origin,
            wait_for_sample=dev.wait_for_sample,
            lateness_window=self.lateness_window,
        )
        # Everything built so far (modules, SQLAlchemy, the estimator) lives as long as the
        # process: moved out of the collector's reach, a full collection no longer walks it
        # while holding the GIL the acquisition thread is waiting for.
        gc.collect()
        gc.freeze()
        self._sensor_t0 = dev.now_s()
        self.acq.start()
        self._ready = True
        self.notifier.ready(f"recording at {s.imu.rate_hz:g} Hz")
        log.info(
            "daemon.ready",
            rate_hz=s.imu.rate_hz,
            method=method,
            sample_rate_hz=round(imu.config.sample_rate_hz, 2),
            gyro_range_dps=imu.config.gyro_range_dps,
            next_block_seq=self.store.next_block_seq,
        )

    async def _probe_until_ok(self) -> None:
        """PROD_ID, self-test and configuration; retried with backoff until they pass."""
        imu_s = self.settings.imu
        imu = self.devices.imu
        backoff = Backoff(0.2, self.settings.daemon.reprobe_max_s)
        t_first = time.monotonic()
        while not self._stop.is_set():
            try:
                await self._io.run(imu.probe, 1.0, timeout_s=5.0)
                test = await self._io.run(imu.self_test, timeout_s=5.0)
                if not test.passed:
                    self._error(f"sensor self-test failed: {test.diag}")
                    log.warning("sensor.self_test_failed", diag=str(test.diag))
                await self._io.run(
                    imu.configure,
                    imu_s.sample_rate_hz,
                    imu_s.filter_taps,
                    imu_s.gyro_range_dps,
                    timeout_s=5.0,
                )
                if self.sensor.state == "lost":
                    self.sensor.recovered(True, time.monotonic() - t_first)
                return
            except (OSError, RuntimeError, TimeoutError) as exc:
                self.sensor.reprobes += 1
                if self.sensor.state != "lost":
                    self.sensor.state = "lost"
                    self._error(f"sensor probe failed: {exc}")
                    log.warning("sensor.probe_failed", error=str(exc), note="retrying")
                self.notifier.status(f"waiting for the IMU: {exc}")
            await self._sleep(backoff.next_s())

    async def _stop_acquisition(self) -> None:
        task = self._startup_task
        if task is not None and not task.done():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(asyncio.shield(task), self._bounded_s(6.0, keep_s=5.0))
        if self.acq is not None:
            try:
                await self._io.run(self.acq.stop, 2.0, timeout_s=self._bounded_s(3.0, keep_s=4.0))
            except TimeoutError:
                log.warning("daemon.acquisition_stop_timeout", note="stopping without it")
        # Behind the partial block (call_soon_threadsafe keeps the order).
        if self._loop is not None:
            self._loop.call_soon(self._blocks.put_nowait, None)
        if self._gps_task is not None:
            self._gps_task.cancel()
        if self._reprobe_task is not None:
            self._reprobe_task.cancel()

    async def _finish(self) -> None:
        self.notifier.stopping()
        try:
            if self.pipeline is not None:
                for rec in self.pipeline.advance(final=True):
                    await self._write_record(rec)
            if self._unstored and self.store is not None:
                await self._write_record(None)
            if self._unstored:
                self._records_lost += len(self._unstored)
                log.error(
                    "storage.records_not_stored_at_stop",
                    records=len(self._unstored),
                    t_first_unix_s=self._unstored[0].t_unix_s,
                    t_last_unix_s=self._unstored[-1].t_unix_s,
                )
            if self.store is not None:
                await self._wait_storage_backlog()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._save_state(), self._bounded_s(5.0, keep_s=2.0))
            await self._drain_outbox()
            self._limiter.flush()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._publish_status(), self._bounded_s(2.0, keep_s=1.5))
            await self._close_outputs()
        except Exception as exc:
            log.error("daemon.shutdown_error", error=str(exc))
            self.exit_code = 1
        finally:
            await self._close_resources()
        log.info(
            "daemon.stopped",
            blocks=self.acq.stats.blocks if self.acq else 0,
            last_seq=self._last_seq,
            records=self._records_written,
        )

    async def _wait_storage_backlog(self) -> None:
        """Wait until everything queued for the storage thread is committed, or until the
        stop deadline says no more: blocks still waiting then are not stored (counted and
        logged), so that the records queued behind them and the stop keep their time."""
        try:
            await self._in_storage(lambda: None, timeout_s=_STOP_STEP_TIMEOUT_S * 3)
            return
        except TimeoutError:
            pass
        dropped = [f for f in self._pending_blocks if f.cancel()]
        self._storage_dropped += len(dropped)
        self._error(f"stopping: {len(dropped)} queued blocks not stored")
        log.error(
            "storage.not_stored_at_stop",
            blocks=len(dropped),
            still_writing=len(self._pending_blocks) - len(dropped),
            note="the storage thread was behind at the stop deadline",
        )

    async def _drain_outbox(self) -> None:
        """After the duration, with drain_s: wait (at most drain_s, a stop request ends it)
        until the uplink has every record acknowledged."""
        if not (self.drain_s > 0 and self._duration_reached and self.uplink is not None):
            return
        self._draining = True
        deadline = time.monotonic() + self.drain_s
        left = -1
        try:
            while time.monotonic() < deadline and not self._drain_abort.is_set():
                left = await self._in_storage(
                    lambda: self.store.outbox_count(include_parked=False), timeout_s=5.0
                )
                self._outbox = left
                if left == 0:
                    break
                with contextlib.suppress(Exception):
                    await self._publish_status()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._drain_abort.wait(), 0.5)
        finally:
            self._draining = False
        log.info("daemon.drained", outbox=left, drain_s=self.drain_s)

    async def _close_outputs(self) -> None:
        """The uplink (after the last record went to the outbox: what it has not sent stays
        there for the next start) and the gpsd server; each bounded in time."""
        uplink, self._uplink_running = self.uplink, False
        if uplink is not None:
            try:
                # the MQTT goodbye (offline status, waiting for its PUBACK) is part of it
                budget_s = max(_STOP_STEP_TIMEOUT_S, getattr(uplink, "close_timeout_s", 0.0))
                await asyncio.wait_for(uplink.close(), self._bounded_s(budget_s, keep_s=1.0))
            except (TimeoutError, Exception) as exc:
                log.warning("uplink.close_failed", error=repr(exc))
        if self.gpsd is not None:
            gpsd, self.gpsd = self.gpsd, None
            with contextlib.suppress(TimeoutError, Exception):
                await asyncio.wait_for(gpsd.stop(), self._bounded_s(1.0, keep_s=0.5))

    async def _close_resources(self) -> None:
        if self.gpsd is not None or (self.uplink is not None and self._uplink_running):
            await self._close_outputs()
        if self._gps_receiver is not None:
            with contextlib.suppress(Exception):
                self._gps_receiver.close()
            self._gps_receiver = None
        if self.store is not None:
            store, self.store = self.store, None
            with contextlib.suppress(Exception):
                await self._in_storage(store.close, timeout_s=_STOP_STEP_TIMEOUT_S, keep_s=0.3)
        if self.devices is not None:
            devices, self.devices = self.devices, None
            try:
                await self._io.run(devices.close, timeout_s=self._bounded_s(2.0))
            except TimeoutError:
                log.warning("daemon.devices_close_timeout", note="exiting without it")
        # Idle threads end at once; a stuck call gets what is left of the stop budget.
        self._storage.shutdown(join_s=self._bounded_s(0.5))
        self._io.shutdown(join_s=self._bounded_s(0.5))

    async def _sleep(self, seconds: float) -> bool:
        """Wait `seconds`, or less when stopping; True when stopping."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._stop.wait(), max(0.0, seconds))
        return self._stop.is_set()

    def _error(self, text: str) -> None:
        self.errors.append({"t_unix_s": time.time(), "error": text})

    # -- blocks -----------------------------------------------------------------------

    async def _blocks_task(self) -> None:
        while True:
            try:
                block = await asyncio.wait_for(self._blocks.get(), 1.0)
            except TimeoutError:
                if self._stop.is_set() and self.acq is None:
                    return
                continue
            if block is None:
                self._records.put_nowait(None)
                return
            try:
                self._on_block(block)
            except Exception as exc:  # one bad block must not end the recording
                self._error(f"block {block.index}: {exc}")
                log.exception("daemon.block_failed", block=block.index)

    def _on_block(self, block: RawBlock) -> None:
        self._last_block_mono = time.monotonic()
        self._blocks_seen += 1
        check = check_block(block.words)
        if self.sensor.observe(check, block.index) == "lost":
            self._error(self.sensor.last_error or "sensor lost")
            self._start_reprobe()
        if check.alarm and time.monotonic() - self._last_diag_mono > 1.0:
            self._last_diag_mono = time.monotonic()
            self._tg.create_task(self._read_diag(), name="diag")
        if check.unreadable < check.frames:
            self._store_block(block)
        assert self.pipeline is not None
        for rec in self.pipeline.add_block(block.words, block.t_unix_s):
            self._records.put_nowait(rec)

    def _store_block(self, block: RawBlock) -> None:
        if self._storage_backlog >= MAX_STORAGE_BACKLOG:
            self._storage_dropped += 1
            if self._storage_dropped == 1:
                self._error("storage thread behind: blocks not stored")
                log.error("storage.backlog_full", backlog=self._storage_backlog)
            return
        self._storage_backlog += 1
        fut = self._storage.submit(self.store.append_block, block.words, block.t_unix_s)
        self._pending_blocks.add(fut)
        fut.add_done_callback(self._block_stored)

    def _block_stored(self, fut: asyncio.Future) -> None:
        self._storage_backlog -= 1
        self._pending_blocks.discard(fut)
        if fut.cancelled():
            return
        exc = fut.exception()
        if exc is None:
            self._last_seq = fut.result()
            if self._storage_dropped:
                self._limiter.resolve("storage.block_failed")
            return
        self._storage_dropped += 1
        if self._limiter.log(
            "error", "storage.block_failed", error=str(exc), note="estimation goes on"
        ):
            self._error(f"block not stored: {exc}")

    async def _read_diag(self) -> None:
        try:
            diag = await self._io.run(self.devices.imu.read_diag, timeout_s=2.0)
        except (OSError, RuntimeError, TimeoutError) as exc:
            log.debug("sensor.diag_unreadable", error=str(exc))
            return
        self.sensor.diag(list(diag.flags))

    def _start_reprobe(self) -> None:
        if self._reprobe_task is None or self._reprobe_task.done():
            self._reprobe_task = self._tg.create_task(self._reprobe(), name="reprobe")

    async def _reprobe(self) -> None:
        backoff = Backoff(0.1, self.settings.daemon.reprobe_max_s)
        t_lost = time.monotonic()
        imu = self.devices.imu
        while not await self._sleep(backoff.next_s()):
            self.sensor.reprobes += 1
            try:
                changed = await self._io.run(imu.ensure_configured, timeout_s=3.0)
            except (OSError, RuntimeError, TimeoutError) as exc:
                self.sensor.detail = f"re-probe {self.sensor.reprobes}: {exc}"
                continue
            self.sensor.recovered(changed, time.monotonic() - t_lost)
            return

    # -- records ----------------------------------------------------------------------

    async def _records_task(self) -> None:
        while True:
            try:
                rec = await asyncio.wait_for(self._records.get(), 0.5)
            except TimeoutError:
                if self._stop.is_set() and self.acq is None:
                    return
                continue
            if rec is None:
                return
            await self._write_record(rec)

    async def _write_record(self, rec: HeadingRecord | None) -> None:
        """Store `rec` (None: only retry), after the records still waiting from failed
        writes, in order: a record not written (a full, busy or corrupt database, a storage
        thread behind) waits in memory and is tried again with the next one."""
        if rec is not None:
            if len(self._unstored) == self._unstored.maxlen:
                self._records_lost += 1
                log.error("storage.record_lost", t_unix_s=self._unstored[0].t_unix_s)
            self._unstored.append(rec)
        while self._unstored:
            job = _CallOnce(self.store.add_heading_record, self._unstored[0])
            try:
                stored = await self._in_storage(job)
            except (StorageError, TimeoutError) as exc:
                if isinstance(exc, TimeoutError) and not job.call_off():
                    # Already being written: it lands in the outbox (and the uplink's pump
                    # finds it there) even though it came too late for this wait.
                    self._unstored.popleft()
                self._records_failed += 1
                if self._limiter.log("error", "storage.record_failed", error=repr(exc)):
                    self._error(f"heading record not stored: {exc!r}")
                return
            self._unstored.popleft()
            self._records_written += 1
            self._outbox += 1
            if self._uplink_running:
                self.uplink.offer(stored)
            if self.gpsd is not None:
                self.gpsd.publish(heading=stored)
            if self._records_failed:
                self._limiter.resolve("storage.record_failed")

    # -- GPS --------------------------------------------------------------------------

    async def _open_gps(self):
        from gyrogate.drivers.gps import GpsReceiver
        from gyrogate.drivers.gps.receiver import GpsConfigError

        dev = self.devices
        gps = await self._io.run(GpsReceiver.open, dev.gps_port, dev.gps_baud, timeout_s=5.0)
        rate = self.settings.gps.rate_hz
        if rate != 1.0:
            try:
                await self._io.run(gps.configure_rate, rate, timeout_s=5.0)
            except (GpsConfigError, TimeoutError) as exc:
                log.warning("gps.rate_not_set", rate_hz=rate, error=str(exc))
        return gps

    async def _gps_loop(self) -> None:
        from gyrogate.drivers.gps.receiver import GpsConfigError, GpsTimeoutError

        backoff = Backoff(0.2, 5.0)
        while not self._stop.is_set():
            if self._gps_receiver is None:
                try:
                    self._gps_receiver = await self._open_gps()
                    backoff.reset()
                except (OSError, GpsConfigError, TimeoutError) as exc:
                    self.gps.last_error = str(exc)
                    self.gps.silent(f"cannot open {self.devices.gps_port}: {exc}")
                    if await self._sleep(backoff.next_s()):
                        return
                    continue
            fixes = self._gps_receiver.fixes(timeout_s=self._gps_silence_wall_s())
            try:
                while True:
                    # Only the port's read is under the port's error handling: what the
                    # fix goes on to (storage, estimator, gpsd) reports its own errors.
                    try:
                        fix = await anext(fixes)
                    except GpsTimeoutError:
                        self.gps.silent(f"no fix for {self.settings.daemon.gps_silence_s:g} s")
                        break
                    except OSError as exc:  # the port failed (unplugged adapter): reopen it
                        self._gps_port_failed(exc)
                        if await self._sleep(backoff.next_s()):
                            return
                        break
                    self._on_fix(fix)
                    if self._stop.is_set():
                        # Python 3.11's wait_for inside the receiver can swallow this task's
                        # cancellation; with fixes still coming the stop would wait forever.
                        return
            finally:
                await fixes.aclose()

    def _gps_port_failed(self, exc: BaseException) -> None:
        self.gps.reopens += 1
        self.gps.silent(f"GPS port failed: {exc}")
        self._error(f"gps: {exc}")
        receiver, self._gps_receiver = self._gps_receiver, None
        try:
            receiver.close()
        except OSError as close_exc:  # pyserial's SerialException is an OSError
            log.debug("gps.close_failed", error=str(close_exc))

    def _gps_silence_wall_s(self) -> float:
        # gps_silence_s is sensor time; at least 1 s of wall time, because at --speed 20
        # 3 s of sensor time is 0.15 s, less than a loaded host can hold a thread up.
        return max(1.0, self.settings.daemon.gps_silence_s / self.devices.time_scale)

    def _on_fix(self, fix: GpsFix) -> None:
        self.gps.fix(
            fix.valid,
            {
                "t_unix_s": fix.t_unix_s,
                "lat_deg": fix.lat_deg,
                "lon_deg": fix.lon_deg,
                "speed_mps": fix.speed_mps,
                "course_deg": fix.course_deg,
                "num_sats": fix.num_sats,
                "hdop": fix.hdop,
            },
        )
        fut = self._storage.submit(self.store.add_fixes, [fix])
        fut.add_done_callback(self._fix_stored)
        if self.gpsd is not None:
            # The receiver's sky completes the TPV (DOPs, geoid separation) and goes as SKY.
            self.gpsd.publish(fix=fix, sky=getattr(self._gps_receiver, "sky", None))
        if self.pipeline is not None:
            self._estimate_fix(fix)

    def _estimate_fix(self, fix: GpsFix) -> None:
        """The fix into the estimator. An error here is the estimator's, not the GPS's:
        reported as such (once per kind, counted), and the GPS goes on being read."""
        pipe = self.pipeline
        try:
            late = pipe.late_fixes
            pipe.add_fix(fix)
            self.gps.late_fixes += pipe.late_fixes - late
            if self._wmm_pending and fix.valid:
                self._declination_at_fix(fix)
        except Exception as exc:  # a bug in the estimator must not stop the GPS ingest
            self.estimator_errors += 1
            if self._limiter.log("error", "estimator.fix_failed", error=repr(exc)):
                self._error(f"estimator: fix not taken: {exc!r}")
                log.exception("estimator.fix_failed_trace")
            return
        self._limiter.resolve("estimator.fix_failed")

    def _fix_stored(self, fut: asyncio.Future) -> None:
        if not fut.cancelled() and fut.exception() is not None:
            self._error(f"fix not stored: {fut.exception()}")

    # -- periodic ---------------------------------------------------------------------

    async def _status_task(self) -> None:
        while not await self._sleep(self.settings.daemon.status_interval_s):
            try:
                await self._publish_status()
            except Exception as exc:
                self._limiter.log("warning", "status.publish_failed", error=str(exc))
            else:
                self._limiter.resolve("status.publish_failed")

    async def _publish_status(self) -> None:
        if self.store is not None:
            with contextlib.suppress(Exception):
                self._storage_size, self._outbox, self._parked = await self._in_storage(
                    self._storage_snapshot, timeout_s=2.0
                )
            for r in self._storage_size.get("recoveries", [])[self._recoveries_seen :]:
                self._error(f"database corrupt, set aside as {r['set_aside']}: {r['reason']}")
                self._recoveries_seen += 1
        st = redact_mapping(self.status())
        path = await self._io.run(write_status, self.run_dir, st)
        self._keep_room_for("status", path)
        self.notifier.status(status_line(st))

    def _keep_room_for(self, name: str, path: Path) -> None:
        """Tell the store how much room a file of ours beside the database needs to be
        replaced (a write and a rename), so that retention leaves it free: otherwise the
        database grows into the last free byte and the state and status writes fail."""
        store = self.store
        if store is None:
            return
        try:
            same_fs = path.stat().st_dev == self.data_dir.stat().st_dev
            nbytes = path.stat().st_size + _FILE_SLACK_BYTES if same_fs else 0
        except OSError:
            return
        # On the storage thread like every other store call; nothing waits for it.
        self._storage.submit(store.keep_free_for, name, nbytes).add_done_callback(self._room_kept)

    def _room_kept(self, fut: asyncio.Future) -> None:
        if not fut.cancelled() and fut.exception() is not None:
            log.warning("storage.keep_free_failed", error=str(fut.exception()))

    def _storage_snapshot(self) -> tuple[dict[str, Any], int, tuple[int, list]]:
        store = self.store
        size = store.size()
        budget, reason = store.budget_bytes(size)
        ss = store.stats
        return (
            {
                "db_file_bytes": size.db_file_bytes,
                "wal_bytes": size.wal_bytes,
                "used_bytes": size.used_bytes,
                "budget_bytes": budget,
                "budget_reason": reason,
                "blocks_written": ss.blocks_written,
                "blocks_evicted": ss.blocks_evicted,
                "records_evicted": ss.records_evicted,
                "full_events": ss.full_events,
                "corrupt_blocks": ss.corrupt_blocks,
                "recoveries": list(ss.recoveries),
                "last_error": ss.last_error,
                "last_error_s": ss.last_error_s,
            },
            store.outbox_count(),
            store.outbox_parked(),
        )

    def _gps_receiver_counts(self) -> dict[str, int] | None:
        """The open receiver's input counters (bad checksums, unsolicited ACKs, ...) since it
        was opened: what the UART delivered that the driver had to throw away."""
        receiver = self._gps_receiver
        if receiver is None:
            return None
        counts = dataclasses.asdict(receiver.stats)
        return {k: v for k, v in counts.items() if isinstance(v, int)}

    def status(self) -> dict[str, Any]:
        """What `gyrogate status` shows (also written to status.json)."""
        now = time.monotonic()
        acq = self.acq
        a: dict[str, Any] = {"target_rate_hz": self.settings.imu.rate_hz}
        if acq is not None:
            st = acq.stats
            self._rate_window.append((now, st.polls))
            t_old, n_old = self._rate_window[0]
            rate = (st.polls - n_old) / (now - t_old) if now > t_old else math.nan
            p50, p99 = st.lateness.percentiles_ms(50, 99)
            a.update(
                rate_hz=rate,
                polls=st.polls,
                missed=st.missed,
                missed_fraction=st.missed / max(1, st.polls + st.missed),
                late=st.late,
                repeated=st.repeated,
                blocks=st.blocks,
                jitter_p50_ms=p50,
                jitter_p99_ms=p99,
                realtime=st.realtime,
                data_ready=acq._wait_for_sample is not None,
                ready_timeouts=st.ready_timeouts,
                queue=self._blocks.qsize(),
            )
        p = self.pipeline
        e: dict[str, Any] = {
            "method": self.settings.estimator.method,
            **self.declination,
            "errors": self.estimator_errors,
        }
        if p is not None:
            x = p.latest
            e.update(
                t_unix_s=x.t_s,
                heading_deg=x.heading_deg,
                heading_sigma_deg=x.heading_sigma_deg,
                pitch_deg=x.pitch_deg,
                roll_deg=x.roll_deg,
                bias_dps=list(x.bias_dps),
                mag_ok=x.mag_ok,
                samples=p.samples,
                pending_blocks=p.pending_blocks(),
                dropped_frames=p.dropped_frames,
                gaps_s=p.gaps_s,
            )
        storage = dict(self._storage_size)
        storage.update(
            backlog_blocks=self._storage_backlog,
            not_stored_blocks=self._storage_dropped,
            last_seq=self._last_seq,
            max_bytes=self.store.max_bytes if self.store else self.settings.storage.max_bytes,
        )
        dev = self.devices
        sensor_s = dev.now_s() - self._sensor_t0 if dev is not None and self._ready else 0.0
        return {
            "version": 1,
            "pid": os.getpid(),
            "mode": self.mode,
            "devices": dev.description if dev is not None else None,
            "data_dir": str(self.data_dir),
            "vehicle": self.settings.vehicle.id,
            "ready": self._ready,
            "started_unix_s": self._started_unix,
            "updated_unix_s": time.time(),
            "uptime_s": now - self._started_mono,
            "sensor_time_s": sensor_s,
            "acquisition": a,
            "estimate": e,
            "estimator_state": self.state_restore,
            "gps": {**self.gps.as_dict(), "receiver": self._gps_receiver_counts()},
            "sensor": self.sensor.as_dict(),
            "storage": storage,
            "outbox": {
                "backlog": self._outbox,
                "records_written": self._records_written,
                # refused (by the fleet, or by its rules before sending): kept, not sent
                "parked": self._parked[0],
                "parked_reasons": [{"reason": r, "records": n} for r, n in self._parked[1]],
                "records_failed": self._records_failed,
                "records_waiting": len(self._unstored),
                "records_lost": self._records_lost,
            },
            "uplink": self._uplink_status(),
            "gpsd": self._gpsd_status(),
            "errors": list(self.errors),
        }

    async def _state_task(self) -> None:
        while not await self._sleep(self.settings.daemon.state_save_interval_s):
            await self._save_state()

    def _state_path(self) -> Path:
        return self.data_dir / STATE_NAME

    async def _save_state(self) -> None:
        """Snapshot the estimator's state here, on the event loop that updates it (a snapshot
        taken in another thread could be torn between two blocks), then write it in a thread
        (the fsync may take a while on an SD card)."""
        if self.pipeline is None:
            return
        try:
            doc = {
                "version": STATE_VERSION,
                "method": self.pipeline.method,
                "saved_unix_s": time.time(),
                "sensor_t_unix_s": self.pipeline.latest.t_s,
                "declination": self.declination,
                "state": self.pipeline.estimator.get_state(),
            }
            text = json.dumps(doc, default=_jsonable)
        except (TypeError, ValueError) as exc:
            if self._limiter.log("warning", "state.save_failed", error=str(exc)):
                self._error(f"estimator state not saved: {exc}")
            return
        try:
            path = self._state_path()
            await self._io.run(lambda: write_atomic(path, text, fsync=True))
        except OSError as exc:
            if self._limiter.log("warning", "state.save_failed", error=str(exc)):
                self._error(f"estimator state not saved: {exc}")
            return
        self._limiter.resolve("state.save_failed")
        self._keep_room_for("estimator state", self._state_path())

    def _restore_state(self, est: Any, method: str) -> bool:
        """Restore the saved state into `est`. False when the file was refused (unreadable,
        or a state the estimator's check rejects): it is set aside, once, and the caller
        starts a fresh estimator; True otherwise (restored, absent, or of another method)."""
        path = self._state_path()
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(doc, dict):
                raise InvalidStateError("not a JSON object")
        except FileNotFoundError:
            return True
        except (OSError, ValueError) as exc:
            self._refuse_state(path, f"unreadable: {exc}")
            return False
        if doc.get("version") != STATE_VERSION or doc.get("method") != method:
            log.info("state.ignored", path=str(path), method=doc.get("method"), now=method)
            return True
        try:
            est.set_state(doc.get("state"))
        except (InvalidStateError, KeyError, TypeError, ValueError, AttributeError) as exc:
            self._refuse_state(path, f"{type(exc).__name__}: {exc}")
            return False
        self.state_restore = {"restored": True, "saved_unix_s": doc.get("saved_unix_s")}
        log.info("state.restored", path=str(path), saved_unix_s=doc.get("saved_unix_s"))
        return True

    def _refuse_state(self, path: Path, why: str) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        aside = path.with_name(f"{path.name}.bad-{stamp}")
        try:
            path.replace(aside)
        except OSError as exc:
            aside = None
            why += f" (not set aside: {exc})"
        self.state_restore = {
            "restored": False,
            "error": why,
            "set_aside": str(aside) if aside else None,
        }
        self._error(f"estimator state not restored, starting fresh: {why}")
        log.error(
            "state.refused",
            path=str(path),
            error=why,
            set_aside=str(aside) if aside else None,
            note="starting with a fresh estimator",
        )

    async def _watchdog_task(self) -> None:
        interval = watchdog_interval_s()
        if interval is None or not self.notifier.enabled:
            await self._stop.wait()
            return
        last_polls = -1
        while not await self._sleep(interval):
            polls = self.acq.stats.polls if self.acq else 0
            flowing = polls > last_polls and time.monotonic() - self._last_block_mono < max(
                2.0, 2 * interval
            )
            last_polls = polls
            if flowing:
                self.notifier.watchdog()

    async def _deadline_task(self) -> None:
        while not await self._sleep(0.05):
            if self.devices.now_s() - self._sensor_t0 >= self.duration_s:
                log.info("daemon.duration_reached", duration_s=self.duration_s)
                self._duration_reached = True
                self.request_stop()
                return

    # -- uplink, gpsd -----------------------------------------------------------------

    async def _uplink_task(self) -> None:
        """Starts the uplink, retrying with backoff (an absent modem port must not end the
        recording: the outbox keeps the records). It then runs in tasks of its own until
        _finish closes it, after the last record is stored."""
        backoff = Backoff(1.0, 30.0)
        while not self._stop.is_set():
            try:
                await asyncio.wait_for(self.uplink.start(), 30.0)
            except Exception as exc:
                self._uplink_error = f"{type(exc).__name__}: {exc}"
                self._error(f"uplink: {self._uplink_error}")
                log.warning("uplink.start_failed", error=self._uplink_error, note="retrying")
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(self.uplink.close(), _STOP_STEP_TIMEOUT_S)
                if await self._sleep(backoff.next_s()):
                    return
                continue
            self._uplink_error = None
            self._uplink_running = True
            return

    def _uplink_status(self) -> dict[str, Any]:
        if self.uplink is None:
            return {"enabled": False}
        out: dict[str, Any] = {"enabled": True, "running": self._uplink_running}
        if self._uplink_error:
            out["error"] = self._uplink_error
        with contextlib.suppress(Exception):
            out.update(self.uplink.status())
        return out

    def _gpsd_status(self) -> dict[str, Any]:
        g = self.gpsd
        if g is None:
            return {"enabled": False}
        stats = getattr(g, "stats", None)
        out: dict[str, Any] = {"enabled": True, "host": g.host, "port": g.port}
        if stats is not None:
            with contextlib.suppress(Exception):
                out["stats"] = dict(vars(stats))
        return out

    # -- declination ------------------------------------------------------------------

    async def _declination_context(self, context: Any) -> Any:
        """The estimator's context with the declination: the configuration's; in --sim the
        scenario's (unless asked for the WMM); otherwise the World Magnetic Model's at the
        newest stored fix, else the one saved with the estimator state, else unknown until
        the first valid fix (_declination_at_fix)."""
        from dataclasses import replace

        conf = self.settings.estimator.declination_deg
        if conf is not None:
            self.declination = {"declination_deg": conf, "source": "config"}
            return replace(context, declination_deg=conf)
        if not self.declination_from_wmm:
            self.declination = {"declination_deg": context.declination_deg, "source": "scenario"}
            return context
        fix = await self._in_storage(self._newest_valid_fix, timeout_s=30.0)
        if fix is not None:
            return self._wmm_context(context, fix, "stored fix")
        saved = self._saved_declination()
        if saved is not None:
            self.declination = {"declination_deg": saved, "source": "wmm", "at": "saved state"}
            return replace(context, declination_deg=saved)
        self._wmm_pending = True
        self.declination = {"declination_deg": None, "source": "learned"}
        return replace(context, declination_deg=None)

    def _newest_valid_fix(self) -> GpsFix | None:
        for fix in reversed(self.store.fixes()):
            if fix.valid and math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg):
                return fix
        return None

    def _saved_declination(self) -> float | None:
        try:
            doc = json.loads(self._state_path().read_text(encoding="utf-8"))
            d = doc.get("declination") or {}
            if d.get("source") == "wmm" and d.get("declination_deg") is not None:
                value = float(d["declination_deg"])
                # Same rule as the estimator state: a value that is not a declination is
                # not used (the state check then refuses the file as a whole, if need be).
                return value if math.isfinite(value) and abs(value) <= 180.0 else None
        except (OSError, ValueError, TypeError, AttributeError):
            pass
        return None

    def _wmm_context(self, context: Any, fix: GpsFix, at: str) -> Any:
        from dataclasses import replace

        from gyrogate.estimator.declination import earth_field

        alt = fix.alt_m if math.isfinite(getattr(fix, "alt_m", math.nan)) else 0.0
        f = earth_field(fix.lat_deg, fix.lon_deg, alt, fix.t_unix_s)
        self.declination = {
            "declination_deg": f.declination_deg,
            "source": "wmm",
            "at": at,
            "model": f.model,
        }
        log.info(
            "declination.wmm",
            declination_deg=round(f.declination_deg, 3),
            model=f.model,
            lat_deg=round(fix.lat_deg, 4),
            lon_deg=round(fix.lon_deg, 4),
            at=at,
        )
        return replace(
            context,
            declination_deg=f.declination_deg,
            mag_field_gauss=context.mag_field_gauss or f.total_gauss,
            mag_dip_deg=context.mag_dip_deg if context.mag_dip_deg is not None else f.dip_deg,
        )

    def _declination_at_fix(self, fix: GpsFix) -> None:
        """The first valid fix of a run that started without a declination: a new estimator
        with the WMM's, carrying the learned state over (get_state/set_state), so heading,
        biases and tilt continue where they were."""
        self._wmm_pending = False
        pipe = self.pipeline
        try:
            context = self._wmm_context(self._context, fix, "first fix")
            new = make_estimator(pipe.method, context)
            new.set_state(json.loads(json.dumps(pipe.estimator.get_state(), default=_jsonable)))
        except Exception as exc:
            self.declination = {"declination_deg": None, "source": "learned"}
            self._error(f"declination from the WMM not applied: {exc}")
            log.warning("declination.not_applied", error=str(exc))
            return
        self._context = context
        pipe.estimator = new

    # -- SIGHUP -----------------------------------------------------------------------

    def reload(self) -> None:
        """Reread the configuration file. Live: log level, vehicle id, storage.max_bytes
        and the [daemon] intervals (status, state, heading, GPS silence and hold, re-probe).
        Everything about the devices (imu, gps), the estimator method and the data
        directory needs a restart: those changes are logged and not applied."""
        if self.config_path is None:
            log.info("daemon.reload", note="no configuration file to reload")
            return
        from gyrogate.settings import ConfigError, load_settings_file

        self.notifier.notify("RELOADING=1", f"MONOTONIC_USEC={time.clock_gettime_ns(1) // 1000}")
        try:
            new = load_settings_file(GatewaySettings, self.config_path)
        except ConfigError as exc:
            self._error(f"reload failed: {exc}")
            log.error("daemon.reload_failed", error=str(exc), note="keeping the old settings")
            self.notifier.ready()
            return
        old = self.settings
        restart = [
            name
            for name in ("imu", "gps", "uplink", "gpsd")
            if getattr(old, name, None) != getattr(new, name, None)
        ]
        if old.estimator != new.estimator:
            restart.append("estimator")
        if old.storage.data_dir != new.storage.data_dir:
            restart.append("storage.data_dir")
        if old.daemon.realtime_priority != new.daemon.realtime_priority or (
            old.daemon.data_ready_chip,
            old.daemon.data_ready_line,
        ) != (new.daemon.data_ready_chip, new.daemon.data_ready_line):
            restart.append("daemon (realtime, data ready)")
        configure_logging(new.log.level)
        if self.store is not None:
            self.store.max_bytes = new.storage.max_bytes
        if self.pipeline is not None:
            self.pipeline.vehicle = new.vehicle.id
            self.pipeline.heading_interval_s = new.daemon.heading_interval_s
            self.pipeline.gps_hold_s = new.daemon.gps_hold_s
        from dataclasses import replace

        self.settings = replace(
            old,
            vehicle=new.vehicle,
            storage=replace(old.storage, max_bytes=new.storage.max_bytes),
            log=new.log,
            daemon=replace(
                new.daemon,
                realtime_priority=old.daemon.realtime_priority,
                data_ready_chip=old.daemon.data_ready_chip,
                data_ready_line=old.daemon.data_ready_line,
            ),
        )
        log.info("daemon.reloaded", needs_restart=restart or None)
        self.notifier.ready()
