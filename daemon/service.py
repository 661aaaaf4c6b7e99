"""The gateway service: the daemon's components, wired and supervised.

`GatewayService` is an async context manager. Entering it opens the store and the devices
and starts the components in one TaskGroup under the Supervisor's restart rule
(daemon/supervisor.py): sensor (daemon/sensor.py), storage (storage_writer.py), estimator
(estimation.py), gps (gps_ingest.py), events (driving_events.py), uplink and gpsd when
configured (outputs.py), status, watchdog and deadline (periodic.py). Each gives its own
sections of status.json (`status()`) and its part of the stop (`stop_steps()`), run in the
phase order of daemon/stopping.py within one deadline from the stop request (SIGTERM,
SIGINT, the duration); SIGHUP is daemon/reload.py. Threads: daemon/threads.py.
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

from gyrogate.daemon.devices import Devices
from gyrogate.daemon.driving_events import DrivingEventsRunner
from gyrogate.daemon.estimation import STATE_NAME, STATE_VERSION, EstimatorRunner
from gyrogate.daemon.gps_ingest import GpsIngest
from gyrogate.daemon.outputs import GpsdOutput, UplinkOutput
from gyrogate.daemon.periodic import Deadline, StatusPublisher, Watchdog
from gyrogate.daemon.reload import reload_settings
from gyrogate.daemon.sdnotify import Notifier
from gyrogate.daemon.sensor import SensorSupervisor
from gyrogate.daemon.service_settings import ServiceSettings
from gyrogate.daemon.stopping import (
    CLOSING_PHASES,
    STOP_BUDGET_S,
    StopClock,
    StopStep,
    run_phases,
    run_stop,
)
from gyrogate.daemon.storage_writer import StorageWriter
from gyrogate.daemon.supervisor import Component, Supervisor, status_sections
from gyrogate.daemon.threads import GuardedStore, IoExecutor, StorageExecutor
from gyrogate.log import RepeatLimiter, get_logger
from gyrogate.storage import BlockStore

if TYPE_CHECKING:
    from gyrogate.daemon.acquisition import AcquisitionThread
    from gyrogate.daemon.health import GpsHealth, SensorHealth
    from gyrogate.daemon.pipeline import Pipeline
    from gyrogate.uplink.service import UplinkService

log = get_logger("gyrogate.daemon")

_T = TypeVar("_T")
_Ts = TypeVarTuple("_Ts")

__all__ = ["STATE_NAME", "STATE_VERSION", "STOP_BUDGET_S", "GatewayService", "ServiceSettings"]


class GatewayService:
    """settings: the sections the daemon reads (a ServiceSettings: GatewaySettings).
    open_devices: returns the Devices to run on (car or sim). data_dir: database and
    estimator state. run_dir: where status.json goes. reload_settings: SIGHUP's new
    settings (raises gyrogate.settings.ConfigError; None: nothing to reload). duration_s:
    stop after this much sensor time (None: run until stopped). store_options: extra
    BlockStore.open keyword arguments (e.g. max_page_count). notifier: systemd notify
    (default: $NOTIFY_SOCKET)."""

    def __init__(
        self,
        settings: ServiceSettings,
        open_devices: Callable[[], Devices],
        *,
        data_dir: str | os.PathLike[str],
        run_dir: str | os.PathLike[str],
        reload_settings: Callable[[], ServiceSettings] | None = None,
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
        self._reload_settings = reload_settings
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
        self.errors: deque[dict[str, Any]] = deque(maxlen=20)
        self.store: BlockStore | None = None
        self.store_guard: GuardedStore | None = None
        self.devices: Devices | None = None
        self.limiter = RepeatLimiter(log)
        self.exit_code = 0
        self.stop_clock = StopClock()
        self.storage = StorageExecutor(lambda: self.stop_clock.deadline_s)
        self.io = IoExecutor()
        # the components; the outputs once their settings say so and the store is open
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
        self._started_unix = time.time()
        self._started_mono = time.monotonic()

    @property
    def components(self) -> list[Component]:
        """In the order they start, give status and stop. The sensor starts in a component
        of its own: an absent IMU delays READY=1 while status, the GPS and the uplink run."""
        every: list[Component | None] = [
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
        return [c for c in every if c is not None]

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
        return self.stop_clock.stopping.is_set()

    @property
    def duration_reached(self) -> bool:
        return self.deadline is not None and self.deadline.reached

    # -- life cycle -------------------------------------------------------------------

    async def __aenter__(self) -> GatewayService:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        try:
            await self._open()
        except BaseException:
            await run_phases(CLOSING_PHASES, self._stop_steps(), self.stop_clock)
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
        for c in self.components:
            self.supervisor.start(c)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.request_stop()
        tg = self._tg
        assert tg is not None
        steps = self._stop_steps()
        if not await run_stop(
            steps, self.stop_clock, lambda: tg.__aexit__(None, None, None), self.notifier.stopping
        ):
            self.exit_code = 1
        log.info(
            "daemon.stopped",
            blocks=self.acq.stats.blocks if self.acq else 0,
            last_seq=self.writer.last_seq,
            records=self.writer.records_written,
        )

    def request_stop(self) -> None:
        """Ask the service to stop (signal handlers, the duration, tests). While the outbox
        drains after the duration (drain_s), a stop request ends the drain."""
        # after the duration the drain comes on top of the stop budget
        drain_s = self.drain_s if self.duration_reached and self.uplink else 0.0
        self.stop_clock.request(drain_s)

    def _fatal(self, why: str) -> None:
        """An essential component failed for good: the daemon ends with exit code 1."""
        self.exit_code = 1
        self.error(f"stopping: {why}")
        self.request_stop()

    async def wait_stopped(self) -> None:
        await self.stop_clock.stopping.wait()

    async def sleep(self, seconds: float) -> bool:
        """Wait `seconds`, or less when stopping; True when stopping."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self.wait_stopped(), max(0.0, seconds))
        return self.stopping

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
        await self.writer.open(self.store_options)
        await self.events.open()
        self.estimation.open()
        if s.uplink.enabled:
            self.uplink_output = UplinkOutput.on_store(self)
        self.devices = await self.io.run(self._open_devices, timeout_s=30.0)
        log.info("daemon.devices", devices=self.devices.description, data_dir=str(self.data_dir))
        if s.gpsd.enabled:
            self.gpsd = await GpsdOutput.serving(self)

    def _stop_steps(self) -> list[StopStep]:
        """The components' steps, then the service's own: the devices and the threads."""
        return [step for c in self.components for step in c.stop_steps()] + [
            StopStep("release", self._close_devices, timeout_s=2.0),
            StopStep("release", self._end_threads, timeout_s=0.5),
        ]

    async def _close_devices(self, budget_s: float) -> None:
        if self.devices is None:
            return
        devices, self.devices = self.devices, None
        try:
            await self.io.run(devices.close, timeout_s=budget_s)
        except TimeoutError:
            log.warning("daemon.devices_close_timeout", note="exiting without it")

    async def _end_threads(self, budget_s: float) -> None:
        # Idle threads end at once; a stuck call gets what is left of the stop budget.
        self.storage.shutdown(join_s=budget_s)
        self.io.shutdown(join_s=self.stop_clock.bounded_s(0.5))

    # -- status -----------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """What `gyrogate status` shows (also written to status.json): the service's
        identity, then each component's sections."""
        dev = self.devices
        return {
            "version": 1,
            "pid": os.getpid(),
            "mode": self.mode,
            "devices": dev.description if dev is not None else None,
            "data_dir": str(self.data_dir),
            "vehicle": self.settings.vehicle.id,
            "started_unix_s": self._started_unix,
            "updated_unix_s": time.time(),
            "uptime_s": time.monotonic() - self._started_mono,
            # the outputs not configured
            "uplink": {"enabled": False},
            "gpsd": {"enabled": False},
            **status_sections(self.components),
            "components": self.supervisor.status() if self.supervisor else {},
            "errors": list(self.errors),
        }

    # -- SIGHUP -----------------------------------------------------------------------

    def reload(self) -> None:
        """Reread the configuration; what is live is applied (daemon/reload.py)."""
        if self._reload_settings is None:
            log.info("daemon.reload", note="no configuration file to reload")
            return
        self.settings = reload_settings(
            self.settings, self._reload_settings, self.supervisor, self.notifier, self.error
        )
