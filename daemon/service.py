"""The gateway service: the daemon's components, wired and supervised.

`GatewayService` is an async context manager. Entering it opens the store and the devices
and starts the components in one TaskGroup under the Supervisor's restart rule
(daemon/supervisor.py):

- sensor (SensorSupervisor, daemon/sensor.py): probe, configuration, acquisition thread,
  each block's health check, re-probe;
- storage (StorageWriter, daemon/storage_writer.py): blocks, fixes and heading records
  through the one storage thread;
- estimator (EstimatorRunner, daemon/estimation.py): pipeline, declination, learned-state
  file;
- gps (GpsIngest, daemon/gps_ingest.py): fixes from the receiver;
- events (DrivingEventsRunner, daemon/driving_events.py): the driving events and the event
  data recorder, fed every block and fix; its detector-state file;
- uplink, gpsd (daemon/outputs.py), when configured;
- status, watchdog, deadline (daemon/periodic.py).

Threads (daemon/threads.py): the acquisition thread, the storage thread (the only one that
touches the BlockStore) and `gyrogate-io` workers; the rest runs on the event loop. Leaving
the context (request_stop: SIGTERM, SIGINT, the duration) stops the acquisition (the
partial block is handed on), drains the blocks, estimates the last one, waits for the
storage thread, saves the estimator's state and closes everything, within STOP_BUDGET_S.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar, TypeVarTuple

from gyrogate.app.config import GatewaySettings
from gyrogate.backoff import Backoff
from gyrogate.daemon.devices import Devices
from gyrogate.daemon.driving_events import DrivingEventsRunner
from gyrogate.daemon.estimation import STATE_NAME, STATE_VERSION, EstimatorRunner
from gyrogate.daemon.gps_ingest import GpsIngest
from gyrogate.daemon.outputs import GpsdOutput, UplinkOutput
from gyrogate.daemon.periodic import Deadline, StatusPublisher, Watchdog
from gyrogate.daemon.sdnotify import Notifier
from gyrogate.daemon.sensor import SensorSupervisor
from gyrogate.daemon.storage_writer import STOP_STEP_TIMEOUT_S, StorageWriter
from gyrogate.daemon.supervisor import Component, Supervisor
from gyrogate.daemon.threads import GuardedStore, IoExecutor, StorageExecutor
from gyrogate.log import RepeatLimiter, configure_logging, get_logger
from gyrogate.storage import BlockStore, StorageError
from gyrogate.storage.recording import database_path

if TYPE_CHECKING:
    from gyrogate.daemon.acquisition import AcquisitionThread
    from gyrogate.daemon.health import GpsHealth, SensorHealth
    from gyrogate.daemon.pipeline import Pipeline
    from gyrogate.uplink.service import UplinkService

log = get_logger("gyrogate.daemon")

_T = TypeVar("_T")
_Ts = TypeVarTuple("_Ts")

# GatewaySettings: what the components' apply() takes, the one place the daemon names the
# composed configuration (the exception listed in pyproject.toml's [tool.importlinter]).
__all__ = ["STATE_NAME", "STATE_VERSION", "STOP_BUDGET_S", "GatewayService", "GatewaySettings"]

# From a stop request to the exit, everything included: under systemd's TimeoutStopSec=10s
# (systemd/gyrogate.service), with room for the interpreter's own exit.
STOP_BUDGET_S = 6.5
_STATUS_ERRORS = (OSError, TimeoutError, TypeError, ValueError)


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
        data_dir: str | os.PathLike[str],
        run_dir: str | os.PathLike[str],
        config_path: str | os.PathLike[str] | None = None,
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
        self.drain_s = drain_s
        # Unset declination: the WMM's (the car); in --sim the scenario's unless asked.
        self.declination_from_wmm = (
            settings.estimator.declination_deg is None
            if declination_from_wmm is None
            else declination_from_wmm
        )
        self.mag_cal: tuple[list[float], list[list[float]]] | None = None
        self.errors: deque[dict[str, Any]] = deque(maxlen=20)
        self.store: BlockStore | None = None
        self.store_guard: GuardedStore | None = None
        self.devices: Devices | None = None
        self.limiter = RepeatLimiter(log)
        self.exit_code = 0
        self.storage = StorageExecutor(lambda: self._stop_deadline)
        self.io = IoExecutor()
        # the components
        self.sensor_supervisor = SensorSupervisor(self, lateness_window)
        self.writer = StorageWriter(self, None)
        self.estimation = EstimatorRunner(self)
        self.gps_ingest = GpsIngest(self)
        self.events = DrivingEventsRunner(self)
        self.status_publisher = StatusPublisher(self)
        self.watchdog = Watchdog(self)
        self.deadline = Deadline(self, duration_s) if duration_s is not None else None
        self.uplink_output: UplinkOutput | None = None
        self.gpsd: GpsdOutput | None = None
        self.supervisor: Supervisor | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._stop = asyncio.Event()
        self._stop_deadline: float | None = None
        self._draining = False
        self._drain_abort = asyncio.Event()
        self._started_unix = time.time()
        self._started_mono = time.monotonic()

    # -- what tests, benches and the command line look at ------------------------------

    @property
    def acq(self) -> AcquisitionThread | None:
        return self.sensor_supervisor.acq

    @property
    def sensor(self) -> SensorHealth:
        return self.sensor_supervisor.health

    @property
    def gps(self) -> GpsHealth:
        return self.gps_ingest.health

    @property
    def pipeline(self) -> Pipeline | None:
        return self.estimation.pipeline

    @property
    def uplink(self) -> UplinkService | None:
        return self.uplink_output.uplink if self.uplink_output is not None else None

    @property
    def opened_store(self) -> BlockStore:
        """The store, for the components: it is open before they start and closed after."""
        assert self.store is not None, "the store is not open"
        return self.store

    @property
    def opened_devices(self) -> Devices:
        """The devices, for the components: open before they start, closed after."""
        assert self.devices is not None, "the devices are not open"
        return self.devices

    @property
    def ready(self) -> bool:
        return self.sensor_supervisor.ready

    @property
    def records_written(self) -> int:
        return self.writer.records_written

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # -- life cycle -------------------------------------------------------------------

    async def __aenter__(self) -> GatewayService:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        try:
            await self._open()
        except BaseException:
            await self._close_resources()
            raise
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        self.supervisor = Supervisor(
            self._tg,
            stopping=lambda: self.stopping,
            sleep=self.sleep,
            on_error=self.error,
            on_fatal=self._fatal,
        )
        # The sensor starts in a component of its own: an absent IMU delays READY=1 while
        # status, the GPS and the uplink run.
        components: list[Component | None] = [
            self.sensor_supervisor,
            self.writer,
            self.status_publisher,
            self.estimation,
            self.watchdog,
            self.deadline,
            self.uplink_output,
            self.gpsd,
            self.gps_ingest,
            self.events,
        ]
        for c in components:
            if c is not None:
                self.supervisor.start(c)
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
            drain_s = self.drain_s if self._duration_reached() and self.uplink else 0
            self._stop_deadline = now + STOP_BUDGET_S + drain_s
            log.info("daemon.stopping", budget_s=STOP_BUDGET_S + drain_s)
        elif self._draining:
            self._stop_deadline = min(self._stop_deadline, now + STOP_BUDGET_S)
        if self._draining:
            self._drain_abort.set()
        self._stop.set()

    def _fatal(self, why: str) -> None:
        """An essential component failed for good: the daemon ends with exit code 1."""
        self.exit_code = 1
        self.error(f"stopping: {why}")
        self.request_stop()

    def _duration_reached(self) -> bool:
        return self.deadline is not None and self.deadline.reached

    def _bounded_s(self, timeout_s: float, keep_s: float = 0.0) -> float:
        """timeout_s, or less once stopping: what is left to the stop deadline after keep_s
        for the steps that follow (at least a moment, so a step can still finish)."""
        if self._stop_deadline is None:
            return timeout_s
        return min(timeout_s, max(0.05, self._stop_deadline - keep_s - time.monotonic()))

    async def wait_stopped(self) -> None:
        await self._stop.wait()

    async def sleep(self, seconds: float) -> bool:
        """Wait `seconds`, or less when stopping; True when stopping."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._stop.wait(), max(0.0, seconds))
        return self._stop.is_set()

    def install_signal_handlers(self) -> None:
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, self.request_stop)
        loop.add_signal_handler(signal.SIGINT, self.request_stop)
        loop.add_signal_handler(signal.SIGHUP, self.reload)

    async def in_storage(
        self,
        fn: Callable[[*_Ts], _T],
        *args: *_Ts,
        timeout_s: float = 10.0,
        keep_s: float = 2.5,
    ) -> _T:
        """fn(*args) in the storage thread; once stopping, bounded by the stop deadline less
        keep_s (the state, the status and the closing come after)."""
        return await self.storage.call(fn, *args, timeout_s=timeout_s, keep_s=keep_s)

    def error(self, text: str) -> None:
        self.errors.append({"t_unix_s": time.time(), "error": text})

    async def _open(self) -> None:
        s = self.settings
        # A corrupt card must not stop the recording (nor loop under Restart=): the file is
        # set aside and a new database started, at open and while running.
        opts = {"max_bytes": s.storage.max_bytes, "on_corrupt": "recover", **self.store_options}
        self.store_guard = GuardedStore(
            await self.in_storage(
                lambda: BlockStore.open(database_path(self.data_dir), **opts), timeout_s=30.0
            )
        )  # kept after the close: what the thread check counted
        self.store = self.store_guard.as_store()
        self.writer.last_seq = self.store.next_block_seq - 1
        await self.events.open()
        if s.estimator.mag_cal_file:
            from gyrogate.magcal_file import load_mag_calibration

            self.mag_cal = load_mag_calibration(s.estimator.mag_cal_file)
            log.info(
                "magcal.loaded", path=s.estimator.mag_cal_file, hard_iron_gauss=self.mag_cal[0]
            )
        if s.uplink.enabled:
            from gyrogate.uplink.service import UplinkService

            # The secret specs are read here, once: a bad one ends the start (exit 2).
            uplink = UplinkService(
                self.store,
                s.uplink,
                s.vehicle.id,
                secret_specs=True,
                in_storage=self.in_storage,
                restart_backoff=lambda: Backoff(1.0, 30.0),
                events=self.events.outbox,
                edr=self.events.upload,
            )
            uplink.live_tracking = self.estimation.live_tracking  # the fleet's downlink command
            self.uplink_output = UplinkOutput(self, uplink)
        self.devices = await self.io.run(self._open_devices, timeout_s=30.0)
        log.info("daemon.devices", devices=self.devices.description, data_dir=str(self.data_dir))
        if s.gpsd.enabled:
            from gyrogate.gpsd.server import GpsdServer

            server = GpsdServer.from_settings(s.gpsd, self.devices.gps_port)
            await server.start()
            self.gpsd = GpsdOutput(self, server)

    async def _stop_acquisition(self) -> None:
        sup = self.supervisor
        sensor = self.sensor_supervisor
        task = sup.tasks.get(sensor.name) if sup is not None else None
        if task is not None and not task.done() and sensor.acq is None:
            # Still probing (an absent sensor): a probe call may take its full timeout.
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, TimeoutError):
                await asyncio.wait_for(asyncio.shield(task), self._bounded_s(6.0, keep_s=5.0))
        await sensor.stop(self._bounded_s(3.0, keep_s=4.0))
        gps_task = sup.tasks.get(self.gps_ingest.name) if sup is not None else None
        if gps_task is not None:
            gps_task.cancel()

    async def _finish(self) -> None:
        self.notifier.stopping()
        try:
            for rec in self.estimation.finish():
                await self.writer.write_record(rec)
            self.events.finish()
            await self.writer.finish()
            try:
                await asyncio.wait_for(
                    asyncio.gather(self.estimation.save_state(), self.events.save_state()),
                    self._bounded_s(5.0, keep_s=2.0),
                )
            except TimeoutError:
                log.warning("state.not_saved_at_stop", note="the stop deadline came first")
            await self._drain_outbox()
            self.limiter.flush()
            try:
                await asyncio.wait_for(
                    self.status_publisher.publish(), self._bounded_s(2.0, keep_s=1.5)
                )
            except _STATUS_ERRORS as exc:
                log.warning("status.not_published_at_stop", error=repr(exc))
            await self._close_outputs()
        except Exception as exc:  # the closing below must still run: logged, exit code 1
            log.exception("daemon.shutdown_error", error=str(exc))
            self.exit_code = 1
        finally:
            await self._close_resources()
        log.info(
            "daemon.stopped",
            blocks=self.acq.stats.blocks if self.acq else 0,
            last_seq=self.writer.last_seq,
            records=self.writer.records_written,
        )

    async def _drain_outbox(self) -> None:
        """After the duration, with drain_s: the uplink's drain (a stop request ends it)."""
        if not (self.drain_s > 0 and self._duration_reached() and self.uplink_output):
            return
        self._draining = True
        try:
            await self.uplink_output.drain(self.drain_s, self._drain_abort)
        finally:
            self._draining = False

    async def _close_outputs(self) -> None:
        """The uplink (after the last record went to the outbox: what it has not sent stays
        there for the next start) and the gpsd server; each bounded in time."""
        up = self.uplink_output
        if up is not None and up.running:
            # the MQTT goodbye (offline status, waiting for its PUBACK) is part of it
            budget_s = max(STOP_STEP_TIMEOUT_S, getattr(up.uplink, "close_timeout_s", 0.0))
            await up.close(self._bounded_s(budget_s, keep_s=1.0))
        if self.gpsd is not None:
            await self.gpsd.close(self._bounded_s(1.0, keep_s=0.5))

    async def _close_resources(self) -> None:
        await self._close_outputs()
        self.gps_ingest.close()
        await self.events.close()
        if self.store is not None:
            store, self.store = self.store, None
            try:
                await self.in_storage(store.close, timeout_s=STOP_STEP_TIMEOUT_S, keep_s=0.3)
            except (StorageError, OSError, TimeoutError) as exc:
                log.warning("storage.close_failed", error=repr(exc))
        if self.devices is not None:
            devices, self.devices = self.devices, None
            try:
                await self.io.run(devices.close, timeout_s=self._bounded_s(2.0))
            except TimeoutError:
                log.warning("daemon.devices_close_timeout", note="exiting without it")
        # Idle threads end at once; a stuck call gets what is left of the stop budget.
        self.storage.shutdown(join_s=self._bounded_s(0.5))
        self.io.shutdown(join_s=self._bounded_s(0.5))

    # -- status -----------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """What `gyrogate status` shows (also written to status.json)."""
        dev = self.devices
        sensor = self.sensor_supervisor
        return {
            "version": 1,
            "pid": os.getpid(),
            "mode": self.mode,
            "devices": dev.description if dev is not None else None,
            "data_dir": str(self.data_dir),
            "vehicle": self.settings.vehicle.id,
            "ready": sensor.ready,
            "started_unix_s": self._started_unix,
            "updated_unix_s": time.time(),
            "uptime_s": time.monotonic() - self._started_mono,
            "sensor_time_s": sensor.sensor_time_s(),
            "acquisition": sensor.acquisition_status(),
            "estimate": self.estimation.status(),
            "estimator_state": self.estimation.state_restore,
            "gps": self.gps_ingest.status(),
            "events": self.events.status(),
            "sensor": sensor.status(),
            "storage": self.writer.status(),
            "outbox": {**self.writer.outbox_status(), "policy": self.estimation.policy_status()},
            "uplink": self.uplink_output.status() if self.uplink_output else {"enabled": False},
            "gpsd": self.gpsd.status() if self.gpsd else {"enabled": False},
            "components": self.supervisor.status() if self.supervisor else {},
            "errors": list(self.errors),
        }

    # -- SIGHUP -----------------------------------------------------------------------

    def reload(self) -> None:
        """Reread the configuration file. Live: log level, vehicle id, storage.max_bytes
        and the [daemon] intervals (status, state, heading, GPS silence and hold, re-probe).
        Everything about the devices (imu, gps), the estimator, the uplink, gpsd and the
        data directory needs a restart: each component says so, and it is logged, not
        applied."""
        if self.config_path is None:
            log.info("daemon.reload", note="no configuration file to reload")
            return
        from gyrogate.settings import ConfigError, apply_live, load_settings_file

        self.notifier.notify("RELOADING=1", f"MONOTONIC_USEC={time.clock_gettime_ns(1) // 1000}")
        try:
            new = load_settings_file(GatewaySettings, self.config_path)
        except ConfigError as exc:
            self.error(f"reload failed: {exc}")
            log.error("daemon.reload_failed", error=str(exc), note="keeping the old settings")
            self.notifier.ready()
            return
        configure_logging(new.log.level)
        # One comparison: the live fields to run with and the key paths waiting for a restart;
        # the components compare against the settings still in force before they change.
        merged, restart = apply_live(self.settings, new)
        components = self.supervisor.apply(new) if self.supervisor is not None else []
        self.settings = merged
        log.info("daemon.reloaded", needs_restart=restart or None, components=components or None)
        self.notifier.ready()
