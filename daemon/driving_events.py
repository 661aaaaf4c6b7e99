"""The driving events and the event data recorder, run by the service.

`DrivingEventsRunner` owns the recorder's file (`<db>.edr.sqlite` beside the main database:
the `EdrStore` and the `EventOutbox`, both opened and used on the storage thread) and the
`EdrUploadQueue`, the windows' upload progress the uplink reads, and the
`EdrComponent` built once the sensor is configured, with the pipeline's gyro range and
mounting. The sensor hands it every RawBlock and the GPS ingest every fix, on the event loop;
the component's writes are jobs on the storage thread (`StorageExecutor.submit`, in order).

The detector's state (`EventState`) is its own file, `events-state.json` beside the
estimator's, written atomically every `state_save_interval_s` and at the stop, and validated
on load as the estimator's is: a file that is not a sound state is set aside, once, and the
detector starts fresh.

A window's post-trigger part is recorded at the sensor's own sample rate: the recorder's
`request_rate` is the sensor supervisor's, which switches the acquisition's poll rate.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar, TypeVarTuple

from gyrogate.daemon.edr_component import EdrComponent
from gyrogate.daemon.status import set_aside
from gyrogate.daemon.stopping import StopStep
from gyrogate.log import get_logger
from gyrogate.records import GpsFix, ImuSeries
from gyrogate.storage.edr import EdrStore, edr_path
from gyrogate.storage.edr_upload import EdrUploadQueue
from gyrogate.storage.event_outbox import EventOutbox
from gyrogate.storage.recording import database_path

if TYPE_CHECKING:
    from gyrogate.daemon.acquisition import RawBlock
    from gyrogate.daemon.service import GatewayService
    from gyrogate.daemon.service_settings import ServiceSettings
    from gyrogate.drivers.adis16405 import Adis16405

log = get_logger("gyrogate.daemon")

_T = TypeVar("_T")
_Ts = TypeVarTuple("_Ts")

EVENTS_STATE_NAME = "events-state.json"
EVENTS_STATE_VERSION = 1


class DrivingEventsRunner:
    name = "events"
    essential = False

    def __init__(self, host: GatewayService) -> None:
        self.host = host
        self.store: EdrStore | None = None
        self.outbox: EventOutbox | None = None
        self.upload: EdrUploadQueue | None = None  # the windows' upload (uplink)
        self.component: EdrComponent | None = None
        self.state_restore: dict[str, Any] = {"restored": False}
        self.errors = 0
        self.job_failures = 0

    # -- life cycle -------------------------------------------------------------------

    def path(self) -> Path:
        return edr_path(database_path(self.host.data_dir))

    async def open(self) -> None:
        """The recorder's file, on the storage thread (where every statement on it runs)."""
        h = self.host
        path = self.path()
        self.store = await h.in_storage(EdrStore.open, path, h.settings.edr, timeout_s=30.0)
        self.outbox = await h.in_storage(EventOutbox.open, path, timeout_s=30.0)
        self.upload = await h.in_storage(EdrUploadQueue.open, self.store, timeout_s=30.0)

    def build(self, imu: Adis16405) -> None:
        """The component for the configured sensor (after it is configured), with the saved
        detector state when the file holds a sound one."""
        h = self.host
        s = h.settings
        self.component = EdrComponent(
            vehicle=s.vehicle.id,
            gyro_range_dps=imu.config.gyro_range_dps,
            mounting=imu.mounting,
            run_in_storage=self._in_storage,
            edr_settings=s.edr,
            event_settings=s.events,
            store=self.store,
            outbox=self.outbox,
            heading_deg=self._heading_deg,
            request_rate=h.sensor_supervisor.request_rate,
        )
        self._restore_state()
        h.writer.keep_room_for("events state", self._state_path())

    async def close(self) -> None:
        """The recorder's file."""
        for name in ("upload", "outbox", "store"):
            item = getattr(self, name)
            if item is None:
                continue
            setattr(self, name, None)
            try:
                await self.host.in_storage(item.close, timeout_s=2.0, keep_s=0.3)
            except (OSError, TimeoutError) as exc:
                log.warning("events.close_failed", what=name, error=repr(exc))

    async def run(self) -> None:
        h = self.host
        while not await h.sleep(h.settings.daemon.state_save_interval_s):
            await self.save_state()

    def stop_steps(self) -> list[StopStep]:
        return [
            # before the storage backlog is waited for: the events still open
            StopStep("flush", self._flush, timeout_s=0.0),
            StopStep("save", self._save_at_stop, timeout_s=5.0, keep_s=2.0, together=True),
            # after the storage backlog, so its last jobs ran
            StopStep("close", lambda _budget_s: self.close(), timeout_s=2.0, keep_s=0.3),
        ]

    async def _flush(self, _budget_s: float) -> None:
        if self.component is not None:
            self.component.flush()

    async def _save_at_stop(self, budget_s: float) -> None:
        try:
            await asyncio.wait_for(self.save_state(), budget_s)
        except TimeoutError:
            log.warning("events.state_not_saved_at_stop", note="the stop deadline came first")

    # -- input ------------------------------------------------------------------------

    def on_block(self, block: RawBlock, decoded: tuple[ImuSeries, int] | None = None) -> None:
        """decoded: the block's samples (frames_to_imu), as EdrComponent.add_block takes."""
        comp = self.component
        if comp is None:
            return
        try:
            comp.add_block(block, decoded)
        except (ValueError, TypeError, IndexError, FloatingPointError) as exc:
            # a block the detector cannot take must not end the recording: counted, once logged
            self.errors += 1
            if self.host.limiter.log("error", "events.block_failed", error=repr(exc)):
                self.host.error(f"driving events: block not taken: {exc!r}")
            return
        self.host.limiter.resolve("events.block_failed")

    def on_fix(self, fix: GpsFix) -> None:
        if self.component is not None:
            self.component.add_fix(fix)

    def _heading_deg(self) -> float | None:
        pipe = self.host.estimation.pipeline
        return None if pipe is None else pipe.latest.heading_deg

    def _in_storage(self, fn: Callable[[*_Ts], _T], *args: *_Ts) -> asyncio.Future[_T]:
        fut = self.host.storage.submit(fn, *args)
        fut.add_done_callback(self._job_done)
        return fut

    def _job_done(self, fut: asyncio.Future[_T]) -> None:
        # The recorder handles the card's refusals itself (sqlite3.Error); anything else
        # raised in a job would otherwise sit in a future no one reads.
        if fut.cancelled() or fut.exception() is None:
            return
        self.job_failures += 1
        exc = fut.exception()
        if self.host.limiter.log("error", "events.storage_job_failed", error=repr(exc)):
            self.host.error(f"driving events: storage job failed: {exc!r}")

    # -- state ------------------------------------------------------------------------

    def _state_path(self) -> Path:
        return self.host.data_dir / EVENTS_STATE_NAME

    async def save_state(self) -> None:
        """Snapshot on the event loop (where the detector runs), write on a gyrogate-io
        thread."""
        comp = self.component
        if comp is None:
            return
        try:
            text = json.dumps(
                {
                    "version": EVENTS_STATE_VERSION,
                    "saved_unix_s": time.time(),
                    "state": comp.get_state(),
                },
                allow_nan=False,
            )
        except (TypeError, ValueError) as exc:
            if self.host.limiter.log("warning", "events.state_save_failed", error=str(exc)):
                self.host.error(f"driving events state not saved: {exc}")
            return
        await self.host.estimation.write_state(
            self._state_path(), text, "events.state_save_failed", "driving events"
        )

    def _restore_state(self) -> None:
        comp = self.component
        assert comp is not None
        path = self._state_path()
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(doc, dict) or doc.get("version") != EVENTS_STATE_VERSION:
                raise ValueError("not a version-1 events state")
            comp.set_state(doc["state"])
        except FileNotFoundError:
            return
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            # the detector stays fresh: it only forgets an event open at the stop
            self._refuse_state(path, f"{type(exc).__name__}: {exc}")
            return
        self.state_restore = {"restored": True, "saved_unix_s": doc.get("saved_unix_s")}
        log.info("events.state_restored", path=str(path), saved_unix_s=doc.get("saved_unix_s"))

    def _refuse_state(self, path: Path, why: str) -> None:
        self.state_restore = set_aside(path, why)
        why = self.state_restore["error"]
        self.host.error(f"driving events state not restored, starting fresh: {why}")
        log.error(
            "events.state_refused",
            path=str(path),
            error=why,
            set_aside=self.state_restore["set_aside"],
        )

    # -- status -----------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        return {"events": self.events_status()}

    def events_status(self) -> dict[str, Any]:
        comp = self.component
        out: dict[str, Any] = {
            "enabled": comp is not None,
            "state": self.state_restore,
            "errors": self.errors,
            "storage_job_failures": self.job_failures,
        }
        if comp is not None:
            out.update(comp.status())
        return out

    def apply(self, settings: ServiceSettings) -> bool:
        old = self.host.settings
        if self.component is not None:
            self.component.vehicle = settings.vehicle.id
        return bool(settings.events != old.events or settings.edr != old.edr)
