"""The daemon's periodic components: status, the systemd watchdog and the run's deadline."""

from __future__ import annotations

import asyncio
import time
from typing import TYPE_CHECKING, Any

from gyrogate.daemon.sdnotify import watchdog_interval_s
from gyrogate.daemon.status import status_line, write_status
from gyrogate.daemon.stopping import StopStep
from gyrogate.log import get_logger
from gyrogate.secrets import redact_mapping

if TYPE_CHECKING:
    from gyrogate.daemon.service import GatewayService
    from gyrogate.daemon.service_settings import ServiceSettings

log = get_logger("gyrogate.daemon")

_STATUS_ERRORS = (OSError, TimeoutError, TypeError, ValueError)


class StatusPublisher:
    """status.json (replaced atomically) and systemd's STATUS= line every
    `status_interval_s`; a failed write is logged once and counted, the next one retried."""

    name = "status"
    essential = False

    def __init__(self, host: GatewayService) -> None:
        self.host = host
        self.published = 0

    async def run(self) -> None:
        h = self.host
        while not await h.sleep(h.settings.daemon.status_interval_s):
            try:
                await self.publish()
            except _STATUS_ERRORS as exc:
                # a full card, a run dir gone, a value JSON cannot hold: the next one may go
                h.limiter.log("warning", "status.publish_failed", error=str(exc))
            else:
                h.limiter.resolve("status.publish_failed")

    async def publish(self) -> None:
        h = self.host
        await h.writer.refresh()
        st = redact_mapping(h.status())
        path = await h.io.run(write_status, h.run_dir, st)
        h.writer.keep_room_for("status", path)
        h.notifier.status(status_line(st))
        self.published += 1

    def status(self) -> dict[str, Any]:
        return {}  # what it publishes is the status

    def apply(self, settings: ServiceSettings) -> bool:
        return False  # the interval is read at each wait

    def stop_steps(self) -> list[StopStep]:
        return [StopStep("publish", self._last, timeout_s=2.0, keep_s=1.5)]

    async def _last(self, budget_s: float) -> None:
        """The summaries of the conditions still repeating, then the last status.json."""
        self.host.limiter.flush()
        try:
            await asyncio.wait_for(self.publish(), budget_s)
        except _STATUS_ERRORS as exc:
            log.warning("status.not_published_at_stop", error=repr(exc))


class Watchdog:
    """WATCHDOG=1 at half of WATCHDOG_USEC, only while samples flow: the acquisition polls
    advanced and a block was taken lately. A stalled process is what systemd restarts."""

    name = "watchdog"
    essential = False

    def __init__(self, host: GatewayService) -> None:
        self.host = host
        self.pings = 0

    async def run(self) -> None:
        h = self.host
        interval_s = watchdog_interval_s()
        if interval_s is None or not h.notifier.enabled:
            await h.wait_stopped()
            return
        last_polls = -1
        sensor = h.sensor_supervisor
        while not await h.sleep(interval_s):
            polls = sensor.acq.stats.polls if sensor.acq else 0
            recent = time.monotonic() - sensor.last_block_mono < max(2.0, 2 * interval_s)
            flowing = polls > last_polls and recent
            last_polls = polls
            if flowing:
                h.notifier.watchdog()
                self.pings += 1

    def status(self) -> dict[str, Any]:
        return {}  # systemd's to judge

    def apply(self, settings: ServiceSettings) -> bool:
        return False

    def stop_steps(self) -> list[StopStep]:
        return []


class Deadline:
    """Ends the run after duration_s of sensor time (`--duration`)."""

    name = "deadline"
    essential = False

    def __init__(self, host: GatewayService, duration_s: float) -> None:
        self.host = host
        self.duration_s = duration_s
        self.reached = False

    async def run(self) -> None:
        h = self.host
        while not await h.sleep(0.05):
            if h.sensor_supervisor.sensor_time_s() >= self.duration_s:
                log.info("daemon.duration_reached", duration_s=self.duration_s)
                self.reached = True
                h.request_stop()
                return

    def status(self) -> dict[str, Any]:
        return {}  # the run's end is in the log (daemon.duration_reached)

    def apply(self, settings: ServiceSettings) -> bool:
        return False

    def stop_steps(self) -> list[StopStep]:
        return []
