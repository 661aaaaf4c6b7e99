"""The daemon's outputs as components: the uplink (modem, publisher, pump) and gpsd.

Both are optional (`uplink.enabled`, `gpsd.enabled`) and neither is essential: a modem that
is absent or a port that is taken must not end the recording, the outbox keeps the records.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import TYPE_CHECKING, Any

from gyrogate.backoff import Backoff
from gyrogate.daemon.stopping import StopStep
from gyrogate.drivers.leon_g100.engine import AtError
from gyrogate.log import get_logger
from gyrogate.uplink.wire import PublishError

if TYPE_CHECKING:
    from gyrogate.daemon.service import GatewayService
    from gyrogate.daemon.service_settings import ServiceSettings
    from gyrogate.gpsd.protocol import SkyView
    from gyrogate.gpsd.server import GpsdServer
    from gyrogate.records import GpsFix, HeadingRecord
    from gyrogate.uplink.service import UplinkService

log = get_logger("gyrogate.daemon")

UPLINK_START_TIMEOUT_S = 30.0
UPLINK_CLOSE_TIMEOUT_S = 2.0


class UplinkOutput:
    """Starts the UplinkService, retrying with backoff (1 s .. 30 s); once it runs, its own
    tasks restart themselves (uplink/service.py) until the service closes it, after the
    last record is stored."""

    name = "uplink"
    essential = False

    def __init__(self, host: GatewayService, uplink: UplinkService) -> None:
        self.host = host
        self.uplink = uplink
        self.running = False
        self.error: str | None = None

    @classmethod
    def on_store(cls, host: GatewayService) -> UplinkOutput:
        """The UplinkService on the host's open store and event outbox. Its secret specs
        are read here, once: a bad one ends the start (exit 2)."""
        from gyrogate.uplink.service import UplinkService

        s = host.settings
        uplink = UplinkService(
            host.opened_store,
            s.uplink,
            s.vehicle.id,
            secret_specs=True,
            in_storage=host.in_storage,
            restart_backoff=lambda: Backoff(1.0, 30.0),
            events=host.events.outbox,
            edr=host.events.upload,
        )
        uplink.live_tracking = host.estimation.live_tracking  # the fleet's downlink command
        return cls(host, uplink)

    async def run(self) -> None:
        backoff = Backoff(1.0, 30.0)
        h = self.host
        while not self.running:
            try:
                await asyncio.wait_for(self.uplink.start(), UPLINK_START_TIMEOUT_S)
            except (OSError, TimeoutError, AtError, PublishError, RuntimeError, ValueError) as exc:
                # no modem port, a modem that does not answer, a bad address: retried
                self.error = f"{type(exc).__name__}: {exc}"
                h.error(f"uplink: {self.error}")
                log.warning("uplink.start_failed", error=self.error, note="retrying")
                await self._close_quietly()
                if await h.sleep(backoff.next_delay_s()):
                    return
                continue
            self.error = None
            self.running = True
        await h.wait_stopped()

    async def _close_quietly(self) -> None:
        try:
            await asyncio.wait_for(self.uplink.close(), UPLINK_CLOSE_TIMEOUT_S)
        except (OSError, TimeoutError, AtError, RuntimeError) as exc:
            log.debug("uplink.close_after_failed_start", error=repr(exc))

    async def drain(self, drain_s: float, abort: asyncio.Event) -> None:
        """Wait (at most drain_s, or until `abort`) until every record is acknowledged;
        status goes on meanwhile."""
        h = self.host
        deadline = time.monotonic() + drain_s
        left = -1
        store = h.opened_store
        while time.monotonic() < deadline and not abort.is_set():
            left = await h.in_storage(
                lambda: store.outbox_count(include_parked=False), timeout_s=5.0
            )
            h.writer.outbox = left
            if left == 0:
                break
            try:
                await h.status_publisher.publish()
            except (OSError, TimeoutError, TypeError, ValueError) as exc:
                log.debug("status.not_published", error=repr(exc))
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(abort.wait(), 0.5)
        log.info("daemon.drained", outbox=left, drain_s=drain_s)

    def offer(self, record: HeadingRecord) -> None:
        if self.running:
            self.uplink.offer(record)

    async def close(self, budget_s: float) -> None:
        self.running = False
        try:
            await asyncio.wait_for(self.uplink.close(), budget_s)
        except (OSError, TimeoutError, AtError, PublishError, RuntimeError) as exc:
            log.warning("uplink.close_failed", error=repr(exc))

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {"enabled": True, "running": self.running}
        if self.error:
            out["error"] = self.error
        out.update(self.uplink.status())
        return {"uplink": out}

    def apply(self, settings: ServiceSettings) -> bool:
        return settings.uplink != self.host.settings.uplink

    def stop_steps(self) -> list[StopStep]:
        # After the last record went to the outbox: what it has not sent stays there for
        # the next start. The MQTT goodbye (offline status, its PUBACK) is part of the close.
        close_s = max(UPLINK_CLOSE_TIMEOUT_S, getattr(self.uplink, "close_timeout_s", 0.0))
        return [
            StopStep("drain", self._drain_at_stop, timeout_s=0.0),
            StopStep("disconnect", self._close_at_stop, timeout_s=close_s, keep_s=1.0),
        ]

    async def _drain_at_stop(self, _budget_s: float) -> None:
        """After the duration, with drain_s: its own time, on top of the stop budget."""
        h = self.host
        if h.drain_s > 0 and h.duration_reached:
            await h.stop_clock.drain(lambda abort: self.drain(h.drain_s, abort))

    async def _close_at_stop(self, budget_s: float) -> None:
        if self.running:
            await self.close(budget_s)


class GpsdOutput:
    """The gpsd-compatible server: TPV+SKY per fix, ATT per stored record. It runs in tasks
    of its own from the start; the component holds its place for status and SIGHUP."""

    name = "gpsd"
    essential = False

    def __init__(self, host: GatewayService, server: GpsdServer | None) -> None:
        self.host = host
        self.server = server

    @classmethod
    async def serving(cls, host: GatewayService) -> GpsdOutput:
        """The server started on `gpsd.*`, for the host's open GPS port."""
        from gyrogate.gpsd.server import GpsdServer

        server = GpsdServer.from_settings(host.settings.gpsd, host.opened_devices.gps_port)
        await server.start()
        return cls(host, server)

    async def run(self) -> None:
        await self.host.wait_stopped()

    def publish(
        self,
        fix: GpsFix | None = None,
        heading: HeadingRecord | None = None,
        sky: SkyView | None = None,
    ) -> None:
        if self.server is not None:
            self.server.publish(fix=fix, heading=heading, sky=sky)

    async def close(self, budget_s: float) -> None:
        server, self.server = self.server, None
        if server is None:
            return
        try:
            await asyncio.wait_for(server.stop(), budget_s)
        except (OSError, TimeoutError) as exc:
            log.warning("gpsd.stop_failed", error=repr(exc))

    def status(self) -> dict[str, Any]:
        g = self.server
        if g is None:
            return {"gpsd": {"enabled": False}}
        out: dict[str, Any] = {"enabled": True, "host": g.host, "port": g.port}
        stats = getattr(g, "stats", None)
        if stats is not None:
            out["stats"] = dict(vars(stats))
        return {"gpsd": out}

    def apply(self, settings: ServiceSettings) -> bool:
        return settings.gpsd != self.host.settings.gpsd

    def stop_steps(self) -> list[StopStep]:
        return [StopStep("disconnect", self.close, timeout_s=1.0, keep_s=0.5)]
