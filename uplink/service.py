"""UplinkService: the whole uplink as one async context manager for the daemon.

    async with UplinkService(store, settings.uplink, vehicle=settings.vehicle.id) as uplink:
        ...  # after store.add_heading_record(r): uplink.offer(stored_record)
        uplink.status()  # for `gyrogate status`

transport "modem": the LEON-G100 on `settings.modem.port` (engine, supervisor, sockets) behind
the local SOCKS5 bridge; "direct": the bridge over the OS network. The publisher (MQTT, HTTP
JSON batches or Traccar OsmAnd) goes through the bridge, the pump feeds it from the outbox.
Records that are not offered still go: the pump finds them in the outbox as backlog.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Awaitable, Callable, Mapping
from typing import TYPE_CHECKING, Any, Protocol

from gyrogate.drivers.leon_g100.engine import AtEngine
from gyrogate.drivers.leon_g100.modem import Modem, ModemConfig
from gyrogate.drivers.leon_g100.sockets import ModemSockets
from gyrogate.log import get_logger
from gyrogate.records import HeadingRecord
from gyrogate.settings import resolve_secrets as resolve_secrets_of
from gyrogate.uplink.pump import EdrQueue, EventQueue, InStorage, Outbox, Pump
from gyrogate.uplink.settings import ModemSettings, UplinkSettings
from gyrogate.uplink.socks5 import Connector, DirectConnector, ModemConnector, Socks5Server
from gyrogate.uplink.wire import Publisher

if TYPE_CHECKING:
    import serial

log = get_logger(__name__)

RESTART_DELAY_S = 1.0  # before a task that ended with an error runs again (default)
RESTART_RESET_S = 60.0  # a task that ran this long before failing starts its backoff over
CLOSE_TIMEOUT_S = 2.0  # the pump, the bridge and the modem link
GOODBYE_TIMEOUT_S = 2.0  # MQTT: the wait for the PUBACK of the offline status at a clean stop


class EdrAckQueue(EdrQueue, Protocol):
    """The recorder's upload as the uplink drives it (storage.edr_upload.EdrUploadQueue)."""

    def acknowledge(self, edr_id: int) -> str: ...


class RestartDelays(Protocol):
    """The delays before a task that ended is started again (gyrogate.backoff.Backoff)."""

    def next_delay_s(self) -> float: ...
    def reset(self) -> None: ...


class _FixedDelay:
    """The default restart delay: RESTART_DELAY_S every time."""

    def next_delay_s(self) -> float:
        return RESTART_DELAY_S

    def reset(self) -> None:
        pass


def modem_config(s: ModemSettings) -> ModemConfig:
    return ModemConfig(
        apn=s.apn,
        user=s.user,
        password=s.password,
        registration_timeout_s=s.registration_timeout_s,
        poll_s=s.poll_s,
        backoff_initial_s=s.backoff_initial_s,
        backoff_max_s=s.backoff_max_s,
        reset_after_failures=s.reset_after_failures,
        reset_boot_s=s.reset_boot_s,
    )


def engine_timeouts(s: ModemSettings) -> dict[str, float]:
    return {
        "AT": s.command_timeout_s,
        "AT+CGATT=1": s.attach_timeout_s,
        "AT+UPSDA": s.activate_timeout_s,
        "AT+USOCO": s.connect_timeout_s,
        "AT+UDNSRN": s.dns_timeout_s,
    }


def resolve_secrets(
    s: UplinkSettings, *, environ: Mapping[str, str] | None = None
) -> UplinkSettings:
    """The settings with the secret specs (uplink.mqtt.password, uplink.modem.password,
    uplink.http.token) replaced by the secrets they name, read once; SecretError (exit 2)
    names the key and the reason. The result lives only inside the running service."""
    from gyrogate.secrets import resolve_spec

    return resolve_secrets_of(
        s, lambda key, spec: resolve_spec(key, spec, environ=environ), "uplink"
    )


class UplinkService:
    """Runs modem (or direct), SOCKS5 bridge, publisher and pump as tasks.

    outbox: storage.BlockStore (or anything with the pump's Outbox methods).
    settings: the [uplink] section.
    vehicle: the vehicle id (topics, Traccar device id).
    serial_port: an open pyserial port for the modem; default: opened from settings.
    now_s: the clock that ages live records (s); a simulation passes its own.
    secret_specs: settings hold secret specs (the configuration file's): read them here,
        once. False: they hold the values themselves (tests, benches).
    in_storage: where the pump's outbox calls run (`await in_storage(fn, *args)`): the
        daemon's storage thread; default a worker thread.
    events: the driving events' outbox (storage.event_outbox.EventOutbox), sent before the
        heading records by a publisher that sends events (MQTT, HTTP; not Traccar); None:
        none.
    edr: the event data recorder's upload (storage.edr_upload.EdrUploadQueue): its windows go
        up through a publisher that sends them (MQTT, HTTP), and the fleet's `edr_ack` command
        (uplink.commands) acknowledges a window through it, on the storage thread.
    restart_backoff: makes the delays (an object with next_delay_s() and reset()) before a task
        that ended with an error is started again; default RESTART_DELAY_S each time.

    A task of the uplink (modem, publisher, pump) that ends with an error is logged, counted
    (`restarts` in status) and started again: a dead pump would leave the records in the
    outbox for good while everything else looks alive.
    """

    def __init__(
        self,
        outbox: Outbox,
        settings: UplinkSettings,
        vehicle: str,
        *,
        serial_port: serial.Serial | None = None,
        now_s: Callable[[], float] = time.monotonic,
        secret_specs: bool = False,
        in_storage: InStorage = asyncio.to_thread,
        restart_backoff: Callable[[], RestartDelays] | None = None,
        events: EventQueue | None = None,
        edr: EdrAckQueue | None = None,
    ) -> None:
        self.now_s = now_s
        self.events = events
        self.edr = edr
        self._in_storage = in_storage
        self._restart_backoff = restart_backoff or _FixedDelay
        self.restarts: dict[str, int] = {}
        self.outbox = outbox
        self.settings = resolve_secrets(settings) if secret_specs else settings
        self.vehicle = vehicle
        self._serial = serial_port
        self._own_serial = serial_port is None
        self.engine: AtEngine | None = None
        self.modem: Modem | None = None
        self.socks: Socks5Server | None = None
        self.publisher: Publisher | None = None
        self.pump: Pump | None = None
        # What a live-tracking command does (uplink.commands): set by the daemon before start.
        self.live_tracking: Callable[[float], None] | None = None
        self._tasks: list[asyncio.Task[None]] = []
        # close(): the publisher's goodbye (MQTT: the offline status and its PUBACK) plus the
        # rest; the daemon gives close() this long.
        self.close_timeout_s = CLOSE_TIMEOUT_S + (
            GOODBYE_TIMEOUT_S if self.settings.protocol == "mqtt" else 0.0
        )

    async def __aenter__(self) -> UplinkService:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def start(self) -> None:
        s = self.settings
        connector: Connector
        if s.transport == "modem":
            if self._serial is None:
                import serial

                self._serial = serial.Serial(s.modem.port, s.modem.baud, timeout=0)
            self.engine = AtEngine(self._serial, timeouts_s=engine_timeouts(s.modem))
            await self.engine.start()
            sockets = ModemSockets(self.engine, keepalive_s=s.modem.keepalive_s)
            self.modem = Modem(self.engine, sockets, modem_config(s.modem))
            self._spawn(self.modem.run, "modem")
            connector = ModemConnector(self.modem)
        else:
            connector = DirectConnector()
        self.socks = Socks5Server(connector, "127.0.0.1", s.socks_port)
        await self.socks.start()
        self.publisher = self._make_publisher()
        if hasattr(self.publisher, "commands"):
            self.publisher.commands.on_live_tracking = self._live_tracking
            if self.edr is not None:
                self.publisher.commands.on_edr_ack = self._edr_ack
        if hasattr(self.publisher, "run"):
            self._spawn(self.publisher.run, "publisher")
        if self.modem is not None and hasattr(self.publisher, "kick"):
            self.modem.on_online(self.publisher.kick)
        self.pump = Pump(
            self.outbox,
            self.publisher,
            s.pump,
            now_s=self.now_s,
            in_storage=self._in_storage,
            events=self.events,
            edr=self.edr,
        )
        self._spawn(self.pump.run, "pump")
        log.info("uplink.started", transport=s.transport, protocol=s.protocol)

    def _live_tracking(self, until_unix_s: float) -> None:
        """A validated live-tracking command: the daemon saves every record until then, and
        the pump sends each at once meanwhile (no batch age: live means live)."""
        from gyrogate.uplink.commands import CommandRefused

        if self.live_tracking is None:
            raise CommandRefused("unavailable", "no record policy to switch")
        self.live_tracking(until_unix_s)
        if self.pump is not None:
            self.pump.unbatched_until_unix_s = until_unix_s

    async def _edr_ack(self, edr_id: int) -> str:
        """The fleet has every chunk of the window: acknowledged in the recorder's file."""
        assert self.edr is not None
        return await self._in_storage(self.edr.acknowledge, edr_id)

    def _make_publisher(self) -> Publisher:
        s = self.settings
        port = self.socks.port if self.socks else None
        if s.protocol == "mqtt":
            from gyrogate.uplink.mqtt import MqttPublisher

            return MqttPublisher(
                self.vehicle,
                s.mqtt,
                socks_port=port,
                ack_timeout_s=s.pump.ack_timeout_s,
                goodbye_timeout_s=GOODBYE_TIMEOUT_S,
                encoding=s.encoding,
            )
        from gyrogate.uplink.http import HttpPublisher, TraccarPublisher

        if s.protocol == "traccar":
            return TraccarPublisher(self.vehicle, s.http, socks_port=port)
        return HttpPublisher(self.vehicle, s.http, socks_port=port, encoding=s.encoding)

    def _spawn(self, run: Callable[[], Awaitable[None]], name: str) -> None:
        task = asyncio.get_running_loop().create_task(
            self._keep_running(run, name), name=f"uplink-{name}"
        )
        self._tasks.append(task)

    async def _keep_running(self, run: Callable[[], Awaitable[None]], name: str) -> None:
        """run() until close() cancels it; started again after an error, with backoff."""
        backoff = self._restart_backoff()
        while True:
            t_start_s = time.monotonic()
            try:
                await run()
                reason = "returned"
            except Exception as exc:  # whatever a bug raises: logged, and the task restarted
                reason = repr(exc)
            if time.monotonic() - t_start_s > RESTART_RESET_S:
                backoff.reset()
            self.restarts[name] = self.restarts.get(name, 0) + 1
            delay_s = backoff.next_delay_s()
            log.error(
                "uplink.task_died",
                task=f"uplink-{name}",
                error=reason,
                restarts=self.restarts[name],
                restart_in_s=round(delay_s, 3),
            )
            await asyncio.sleep(delay_s)

    async def close(self) -> None:
        # The pump first (no new sends), the publisher (goodbye), then the link.
        for task in reversed(self._tasks):
            task.cancel()
            # _keep_running lets only cancellation end it
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks.clear()
        if self.socks is not None:
            await self.socks.close()
        if self.engine is not None:
            await self.engine.close()
        if self._own_serial and self._serial is not None:
            self._serial.close()
            self._serial = None  # a later start() opens the port again

    def offer(self, record: HeadingRecord) -> None:
        """A record just stored (with its seq): send it live. Thread-safe."""
        if self.pump is not None:
            self.pump.offer(record)

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "transport": self.settings.transport,
            "protocol": self.settings.protocol,
            "tasks": {t.get_name(): not t.done() for t in self._tasks},
            "restarts": dict(self.restarts),
        }
        if self.modem is not None:
            out["modem"] = self.modem.status()
        if self.socks is not None:
            out["socks"] = self.socks.status()
        if self.publisher is not None:
            out["publisher"] = self.publisher.status()
        if self.pump is not None:
            out["pump"] = self.pump.status()
        return out
