"""The estimator runner: the pipeline, the declination and the learned-state file.

The estimator's state is touched only by the event loop: blocks and fixes go into the
pipeline there, and the state file is snapshotted there (a snapshot taken in another
thread could be torn between two blocks) and only written on a `gyrogate-io` thread.

Declination: `estimator.declination_deg` set -> that (`source: config`); in --sim the
scenario's (`source: scenario`) unless asked for the WMM; otherwise the World Magnetic
Model's at the newest stored valid fix, else the one saved with the estimator state, else
unknown (`source: learned`) until the first valid fix, when a new estimator is built with
the WMM's and the old one's state carried over.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gyrogate.daemon.declination import wmm_context
from gyrogate.daemon.pipeline import Pipeline
from gyrogate.daemon.record_policy import RecordSelector
from gyrogate.daemon.status import set_aside, write_atomic
from gyrogate.daemon.stopping import StopStep
from gyrogate.estimator.api import (
    EstimatorContext,
    HeadingEstimator,
    InvalidStateError,
    make_estimator,
)
from gyrogate.log import get_logger
from gyrogate.records import GpsFix, HeadingRecord, ImuSeries

if TYPE_CHECKING:
    from gyrogate.daemon.service import GatewayService
    from gyrogate.daemon.service_settings import ServiceSettings
    from gyrogate.drivers.adis16405 import Adis16405

log = get_logger("gyrogate.daemon")

STATE_NAME = "estimator-state.json"
STATE_VERSION = 1


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


class EstimatorRunner:
    name = "estimator"
    essential = True

    def __init__(self, host: GatewayService) -> None:
        self.host = host
        self.pipeline: Pipeline | None = None
        self.declination: dict[str, Any] = {"declination_deg": None, "source": None}
        self.state_restore: dict[str, Any] = {"restored": False}
        self.errors = 0
        self.mag_cal: tuple[list[float], list[list[float]]] | None = None
        self._context: EstimatorContext | None = None
        self._wmm_pending = False
        self._mounting_warned = False

    def open(self) -> None:
        """At the start: the magnetometer calibration file (a bad one ends the start)."""
        path = self.host.settings.estimator.mag_cal_file
        if path:
            from gyrogate.magcal_file import load_mag_calibration

            self.mag_cal = load_mag_calibration(path)
            log.info("magcal.loaded", path=path, hard_iron_gauss=self.mag_cal[0])

    async def build(self, context: EstimatorContext, imu: Adis16405) -> None:
        """The estimator (its state restored when the file holds a sound one of the same
        method) and the pipeline around it, for the configured IMU."""
        s = self.host.settings
        method = s.estimator.method
        context = await self._declination_context(context)
        if not imu.mounting.identity and context.mounting_rpy_deg is None:
            # The configured axes are undone when the words are decoded: the estimator is
            # told the rest is no rotation, so it checks the configuration rather than
            # learning a second rotation on top of it (estimator/README.md).
            context = replace(context, mounting_rpy_deg=(0.0, 0.0, 0.0))
        est = make_estimator(method, context)
        if not self._restore_state(est, method):
            est = make_estimator(method, context)
        self.host.writer.keep_room_for("estimator state", self._state_path())
        self.pipeline = Pipeline(
            est,
            gyro_range_dps=imu.config.gyro_range_dps,
            mounting=imu.mounting,
            vehicle=s.vehicle.id,
            method=method,
            heading_interval_s=s.daemon.heading_interval_s,
            gps_hold_s=s.daemon.gps_hold_s,
            mag_cal=self.mag_cal,
            selector=RecordSelector(s.records),
        )
        self._context = context

    def live_tracking(self, until_unix_s: float) -> None:
        """A live-tracking command (uplink.commands, already validated): every candidate
        record is saved until then, and the record policy falls back by itself after."""
        from gyrogate.uplink.commands import CommandRefused

        if self.pipeline is None or self.pipeline.selector is None:
            raise CommandRefused("unavailable", "no estimate running yet")
        self.pipeline.selector.go_live(until_unix_s)

    def policy_status(self) -> dict[str, Any] | None:
        """The record policy's counters (candidates, saves, the reason of each)."""
        if self.pipeline is None or self.pipeline.selector is None:
            return None
        return self.pipeline.selector.status()

    def on_block(
        self,
        words: np.ndarray,
        t_unix_s: np.ndarray,
        decoded: tuple[ImuSeries, int] | None = None,
    ) -> list[HeadingRecord]:
        """decoded: the block's samples (frames_to_imu), as Pipeline.add_block takes."""
        assert self.pipeline is not None
        return self.pipeline.add_block(words, t_unix_s, decoded)

    def finish(self) -> list[HeadingRecord]:
        """The records of the last, partial interval (at the stop)."""
        if self.pipeline is None:
            return []
        return self.pipeline.advance(final=True)

    async def run(self) -> None:
        h = self.host
        while not await h.sleep(h.settings.daemon.state_save_interval_s):
            await self.save_state()

    def stop_steps(self) -> list[StopStep]:
        return [
            StopStep("flush", self._store_last_records, timeout_s=0.0),
            StopStep("save", self._save_at_stop, timeout_s=5.0, keep_s=2.0, together=True),
        ]

    async def _store_last_records(self, _budget_s: float) -> None:
        for rec in self.finish():
            await self.host.writer.write_record(rec)

    async def _save_at_stop(self, budget_s: float) -> None:
        try:
            await asyncio.wait_for(self.save_state(), budget_s)
        except TimeoutError:
            log.warning("state.not_saved_at_stop", note="the stop deadline came first")

    def _state_path(self) -> Path:
        return self.host.data_dir / STATE_NAME

    async def save_state(self) -> None:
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
            if self.host.limiter.log("warning", "state.save_failed", error=str(exc)):
                self.host.error(f"estimator state not saved: {exc}")
            return
        if await self.write_state(self._state_path(), text, "state.save_failed", "estimator"):
            self.host.writer.keep_room_for("estimator state", self._state_path())

    async def write_state(self, path: Path, text: str, event: str, what: str) -> bool:
        """A state file written on a gyrogate-io thread (the fsync may take a while on an SD
        card); a failure logged once as `event` until a write succeeds again."""
        try:
            await self.host.io.run(lambda: write_atomic(path, text, fsync=True))
        except OSError as exc:
            if self.host.limiter.log("warning", event, error=str(exc)):
                self.host.error(f"{what} state not saved: {exc}")
            return False
        self.host.limiter.resolve(event)
        return True

    def _restore_state(self, est: HeadingEstimator, method: str) -> bool:
        """Restore the saved state into `est`. False when the file was refused (unreadable,
        or a state the estimator's check rejects): it is set aside, once, and the caller
        starts a fresh estimator; True otherwise (restored, absent, or of another method)."""
        path = self._state_path()
        try:
            doc: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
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
            state = doc.get("state")
            if not isinstance(state, dict):
                raise InvalidStateError("no state object")
            est.set_state(state)
        except (InvalidStateError, KeyError, TypeError, ValueError, AttributeError) as exc:
            self._refuse_state(path, f"{type(exc).__name__}: {exc}")
            return False
        self.state_restore = {"restored": True, "saved_unix_s": doc.get("saved_unix_s")}
        log.info("state.restored", path=str(path), saved_unix_s=doc.get("saved_unix_s"))
        return True

    def _refuse_state(self, path: Path, why: str) -> None:
        self.state_restore = set_aside(path, why)
        why = self.state_restore["error"]
        self.host.error(f"estimator state not restored, starting fresh: {why}")
        log.error(
            "state.refused",
            path=str(path),
            error=why,
            set_aside=self.state_restore["set_aside"],
            note="starting with a fresh estimator",
        )

    async def _declination_context(self, context: EstimatorContext) -> EstimatorContext:
        """The estimator's context with the declination: the configuration's; in --sim the
        scenario's (unless asked for the WMM); otherwise the World Magnetic Model's at the
        newest stored fix, else the one saved with the estimator state, else unknown until
        the first valid fix (_declination_at_fix)."""
        conf = self.host.settings.estimator.declination_deg
        if conf is not None:
            self.declination = {"declination_deg": conf, "source": "config"}
            return replace(context, declination_deg=conf)
        if not self.host.declination_from_wmm:
            self.declination = {"declination_deg": context.declination_deg, "source": "scenario"}
            return context
        fix = await self.host.in_storage(self._newest_valid_fix, timeout_s=30.0)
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
        for fix in reversed(self.host.opened_store.fixes()):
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

    def _wmm_context(self, context: EstimatorContext, fix: GpsFix, at: str) -> EstimatorContext:
        alt = fix.alt_m if math.isfinite(getattr(fix, "alt_m", math.nan)) else 0.0
        out, f = wmm_context(context, fix.lat_deg, fix.lon_deg, alt, fix.t_unix_s)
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
        return out

    def _declination_at_fix(self, fix: GpsFix) -> None:
        """The first valid fix of a run that started without a declination: a new estimator
        with the WMM's, carrying the learned state over (get_state/set_state), so heading,
        biases and tilt continue where they were."""
        self._wmm_pending = False
        pipe = self.pipeline
        assert pipe is not None and self._context is not None  # a fix reaches it once built
        try:
            context = self._wmm_context(self._context, fix, "first fix")
            new = make_estimator(pipe.method, context)
            new.set_state(json.loads(json.dumps(pipe.estimator.get_state(), default=_jsonable)))
        except (ValueError, KeyError, TypeError) as exc:  # a fix off the model, a state refused
            self.declination = {"declination_deg": None, "source": "learned"}
            self.host.error(f"declination from the WMM not applied: {exc}")
            log.warning("declination.not_applied", error=str(exc))
            return
        self._context = context
        pipe.estimator = new

    def on_fix(self, fix: GpsFix) -> int:
        """The fix into the estimator; returns how many fixes came too late for their block.
        An error here is the estimator's, not the GPS's: reported as such (once per kind,
        counted), and the GPS goes on being read."""
        pipe = self.pipeline
        if pipe is None:
            return 0
        try:
            late = pipe.late_fixes
            pipe.add_fix(fix)
            n_late = pipe.late_fixes - late
            if self._wmm_pending and fix.valid:
                self._declination_at_fix(fix)
        except Exception as exc:  # a bug in the estimator must not stop the GPS ingest
            self.errors += 1
            if self.host.limiter.log("error", "estimator.fix_failed", error=repr(exc)):
                self.host.error(f"estimator: fix not taken: {exc!r}")
                log.exception("estimator.fix_failed_trace")
            return 0
        self.host.limiter.resolve("estimator.fix_failed")
        return n_late

    def mounting_status(self) -> dict[str, Any] | None:
        """The estimator's learned mounting (None: the method has none); a warning logged
        once when it disagrees with the configured one."""
        pipe = self.pipeline
        get = getattr(pipe.estimator, "mounting_status", None) if pipe is not None else None
        if get is None:
            return None
        m: dict[str, Any] = get()
        if m.get("disagrees") and not self._mounting_warned:
            self._mounting_warned = True
            self.host.error(
                f"the learned mounting is {m.get('disagree_deg'):.1f} deg off the configured one"
            )
            log.warning(
                "estimator.mounting_disagrees",
                disagree_deg=round(m["disagree_deg"], 1),
                learned_rpy_deg=[round(m[k], 1) for k in ("roll_deg", "pitch_deg", "yaw_deg")],
                configured=list(self.pipeline.mounting.axes()) if self.pipeline else None,
                note="check imu.mounting",
            )
        return m

    def status(self) -> dict[str, Any]:
        return {
            "estimate": self.estimate_status(),
            "estimator_state": self.state_restore,
            "outbox": {"policy": self.policy_status()},
        }

    def estimate_status(self) -> dict[str, Any]:
        e: dict[str, Any] = {
            "method": self.host.settings.estimator.method,
            **self.declination,
            "errors": self.errors,
        }
        p = self.pipeline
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
                mounting=self.mounting_status(),
            )
        return e

    def apply(self, settings: ServiceSettings) -> bool:
        if self.pipeline is not None:
            self.pipeline.vehicle = settings.vehicle.id
            self.pipeline.heading_interval_s = settings.daemon.heading_interval_s
            self.pipeline.gps_hold_s = settings.daemon.gps_hold_s
        return settings.estimator != self.host.settings.estimator
