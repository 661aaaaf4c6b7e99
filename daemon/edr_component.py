"""Driving events and the event data recorder in the daemon: one object fed every raw block.

`EdrComponent` runs on the event loop, beside the pipeline. Per 40-frame RawBlock it decodes
the raw words to the vehicle frame (the block's gyro range and mounting, as the pipeline
does), looks for a crash (`[edr] trigger_g`) against the detector's gravity estimate, hands
the block to the recorder's ring (storage.edr.EdrRecorder), then feeds the driving-event
detector (estimator.events) with the block and the GPS fixes that came since the last one.
Each event is given to `on_event(DrivingEvent)` (on the event loop) and, with an outbox, queued
as a priority record (storage.event_outbox); an impact inside a frozen window is also written
to that window. Every write is a job for `run_in_storage(fn, *args)`: the daemon's storage
thread, where all SQLite statements run (docs/design.md, "Threads").

The service runs it through daemon/driving_events.py (`DrivingEventsRunner`): built after
the sensor is configured with the pipeline's gyro range and mounting, `run_in_storage` the
storage thread's submit, `add_block` after the estimator, `add_fix` beside it, `flush()` at
the stop, `status()` under `events` in status.json, `get_state()` in `events-state.json`.
"""

from __future__ import annotations

import math
import sqlite3
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from gyrogate.drivers.adis16405.mounting import Mounting
from gyrogate.estimator.events import (
    DrivingEvent,
    EventDetector,
    EventSettings,
    EventState,
    median_of,
)
from gyrogate.log import get_logger
from gyrogate.records import GpsFix, ImuSeries
from gyrogate.storage.edr import Capture, EdrRecorder, EdrSettings, EdrStore, RunInStorage
from gyrogate.storage.event_outbox import EventOutbox
from gyrogate.storage.recording import frames_to_imu

if TYPE_CHECKING:
    from gyrogate.daemon.acquisition import RawBlock

log = get_logger("gyrogate.daemon.edr")
MAX_UNQUEUED = 1000  # events kept in memory while the outbox cannot take them


class EdrComponent:
    """vehicle: for the event records. gyro_range_dps, mounting: to decode the raw words.
    run_in_storage(fn, *args): runs fn on the storage thread, jobs in order (a test may
    call fn at once). store: the recorder's file (None: events only, no recorder).
    outbox: where events wait for the uplink (None: on_event only). on_event: each event,
    on the event loop. on_pre_committed(edr_id): on the storage thread, once a window's
    pre-trigger part is committed. request_rate: see storage.edr. heading_deg: the current
    heading (deg) for the events, e.g. the pipeline's latest estimate; None: no heading."""

    def __init__(
        self,
        *,
        vehicle: str,
        gyro_range_dps: int,
        mounting: Mounting,
        run_in_storage: RunInStorage,
        edr_settings: EdrSettings | None = None,
        event_settings: EventSettings | None = None,
        store: EdrStore | None = None,
        outbox: EventOutbox | None = None,
        on_event: Callable[[DrivingEvent], None] | None = None,
        on_pre_committed: Callable[[int], None] | None = None,
        request_rate: Callable[[float | None], None] | None = None,
        heading_deg: Callable[[], float | None] | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.gyro_range_dps = gyro_range_dps
        self.mounting = mounting
        self.settings = edr_settings or EdrSettings()
        self.detector = EventDetector(event_settings)
        self.run_in_storage = run_in_storage
        self.outbox = outbox
        self.on_event = on_event
        self.heading_deg = heading_deg
        self.recorder: EdrRecorder | None = None
        if store is not None and self.settings.enabled:
            self.recorder = EdrRecorder(
                store,
                self.settings,
                gyro_range_dps,
                mounting.axes(),
                run_in_storage,
                on_pre_committed=on_pre_committed,
                request_rate=request_rate,
            )
        self._fixes: list[GpsFix] = []
        self._recent_fixes: deque[GpsFix] = deque(maxlen=8)
        self._run: list[float] | None = None  # the crash pulse in progress: start, s, peak
        self.events: dict[str, int] = {}
        self.triggers = 0
        self.dropped_frames = 0
        # touched on the storage thread only (_queue)
        self._unqueued: deque[tuple[dict[str, Any], int | None]] = deque(maxlen=MAX_UNQUEUED)
        self.queue_failures = 0
        self.events_lost = 0

    # -- input -------------------------------------------------------------------------

    def add_fix(self, fix: GpsFix) -> None:
        self._recent_fixes.append(fix)
        if fix.valid and math.isfinite(fix.speed_mps):
            self._fixes.append(fix)

    def add_block(
        self, block: RawBlock, decoded: tuple[ImuSeries, int] | None = None
    ) -> list[DrivingEvent]:
        """One RawBlock (words, t_unix_s); the driving events it completed. decoded:
        frames_to_imu's result for this block with the component's gyro range and mounting,
        when the caller has it already (the daemon decodes each block once); None: decoded
        here."""
        if decoded is None:
            decoded = frames_to_imu(block.words, block.t_unix_s, self.gyro_range_dps, self.mounting)
        imu, dropped = decoded
        self.dropped_frames += dropped
        if self.recorder is not None:
            trigger = self._trigger(imu.t_s, imu.accel_g) if len(imu) else None
            at = self._at_trigger(trigger[0]) if trigger else None
            self.recorder.add_block(block.words, block.t_unix_s, trigger, at)
        fixes, self._fixes = self._fixes, []
        # Most blocks come without a fix: none given is what empty columns give.
        gps_t, gps_speed, gps_lat, gps_lon = (
            (np.array([getattr(f, k) for f in fixes], dtype=float) for k in _FIX_FIELDS)
            if fixes
            else (None, None, None, None)
        )
        heading = self._heading()
        events = self.detector.feed(
            imu.t_s,
            imu.accel_g,
            gps_t,
            gps_speed,
            gps_lat,
            gps_lon,
            heading_deg=None if heading is None else np.full(len(imu), heading),
        )
        self._emit(events)
        return events

    def flush(self) -> list[DrivingEvent]:
        """At the stop: the events still open or waiting for their fix."""
        events = self.detector.flush()
        self._emit(events)
        return events

    def get_state(self) -> dict[str, Any]:
        """The detector's state (plain JSON values), to be saved with the estimator's: a
        restart then resumes in the middle of an event."""
        return {"events": self.detector.state.to_dict()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what get_state gave; KeyError, TypeError or ValueError when it is not."""
        self.detector.state = EventState.from_dict(state["events"])

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "events": dict(self.events),
            "events_refused_by_gps": self.detector.state.rejected,
            "triggers": self.triggers,
            # unreadable frames (all-ones or all-zeros words), left out as the pipeline does
            "dropped_frames": self.dropped_frames,
            "events_waiting": len(self._unqueued),
            "queue_failures": self.queue_failures,
            "events_lost": self.events_lost,
        }
        if self.recorder is not None:
            st = self.recorder.store.stats
            out["edr"] = {
                "capturing": self.recorder.capture is not None,
                "windows_made": st.windows_made,
                "windows_refused": st.windows_refused,
                "last_refusal": st.last_refusal,
                "write_failures": st.write_failures,
                "last_failure": st.last_failure,
            }
        return out

    # -- pieces ------------------------------------------------------------------------

    def _heading(self) -> float | None:
        if self.heading_deg is None:
            return None
        h = self.heading_deg()
        return h if h is not None and math.isfinite(h) else None

    def _trigger(self, t: np.ndarray, a: np.ndarray) -> tuple[float, float] | None:
        """(time zero, peak g) of a crash pulse that has been beyond trigger_g for
        trigger_min_s in this block, against the detector's gravity before the block. Time
        zero is where the pulse rose above the impact edge (impact_edge_g, about the most
        tyres give), as the impact event's start: the delta-v counts from there. A pulse
        may begin in the block before: the run is carried over."""
        g = self.detector.state.gravity_g
        g0 = np.asarray(g if g is not None else a[0], dtype=float)
        horiz = np.hypot(a[:, 0] - g0[0], a[:, 1] - g0[1])
        edge = np.isfinite(horiz) & (horiz > self.detector.settings.impact_edge_g)
        if not edge.any():
            self._run = None
            return None
        dt = median_of(np.diff(t)) if len(t) > 1 else 1.0 / 240.0
        fired = None
        for i in range(len(t)):
            if not edge[i]:
                self._run = None
                continue
            if self._run is None:
                # start, time beyond trigger_g, peak, fired
                self._run = [float(t[i]), 0.0, 0.0, 0.0]
            run = self._run
            if horiz[i] > self.settings.trigger_g:
                run[1] += dt
            run[2] = max(run[2], float(horiz[i]))
            strong = run[1] > 0 and run[1] >= self.settings.trigger_min_s - 1e-9
            if strong and not run[3] and fired is None:
                run[3] = 1.0
                fired = (run[0], run[2])
        if fired is not None:
            self.triggers += 1
        return fired

    def _at_trigger(self, t_s: float) -> dict[str, Any]:
        """What is known at the trigger: the newest fix at or before it, the heading."""
        fix = next((f for f in reversed(self._recent_fixes) if f.t_unix_s <= t_s), None)

        def val(x: float | None) -> float | None:
            return float(x) if x is not None and math.isfinite(x) else None

        valid = fix if fix is not None and fix.valid else None
        return {
            "speed_mps": val(valid.speed_mps) if valid else None,
            "course_deg": val(valid.course_deg) if valid else None,
            "lat_deg": val(valid.lat_deg) if valid else None,
            "lon_deg": val(valid.lon_deg) if valid else None,
            "fix_t_unix_s": fix.t_unix_s if fix is not None else None,
            "heading_deg": self._heading(),
        }

    def _emit(self, events: list[DrivingEvent]) -> None:
        for ev in events:
            self.events[ev.kind] = self.events.get(ev.kind, 0) + 1
            d = ev.to_dict()
            cap = None
            if ev.kind == "impact" and self.recorder is not None:
                cap = self.recorder.attach_event(d)
            log.info("events.event", kind=ev.kind, t_unix_s=ev.start_s, peak_g=round(ev.peak_g, 2))
            if self.outbox is not None:
                self.run_in_storage(self._queue, d, cap)
            if self.on_event is not None:
                self.on_event(ev)

    def _queue(self, event: dict[str, Any], cap: Capture | None) -> None:
        """On the storage thread (the window's id is known here: its job ran before this
        one). An event the file refuses (a full card) waits in memory, oldest first, and
        goes in with the next one; beyond MAX_UNQUEUED the oldest is lost, counted."""
        if len(self._unqueued) == self._unqueued.maxlen:
            self.events_lost += 1
            log.error("events.event_lost", lost_event=self._unqueued[0][0])
        self._unqueued.append((event, None if cap is None else cap.edr_id))
        outbox = self.outbox
        assert outbox is not None  # _emit queues only when there is one
        while self._unqueued:
            ev, edr_id = self._unqueued[0]
            try:
                outbox.add(self.vehicle, ev, edr_id)
            except sqlite3.Error as exc:
                self.queue_failures += 1
                if self.queue_failures == 1 or self.queue_failures % 100 == 0:
                    log.error("events.not_queued", error=str(exc), waiting=len(self._unqueued))
                return
            self._unqueued.popleft()


_FIX_FIELDS = ("t_unix_s", "speed_mps", "lat_deg", "lon_deg")
