"""A gpsd-compatible TCP server, so that navigation software reads the gateway's heading.

`GpsdServer` listens (default 127.0.0.1:2947, gpsd's port) and speaks the JSON protocol of
gyrogate.gpsd.protocol: VERSION on connect; `?WATCH={"enable":true,"json":true}` answers DEVICES
and WATCH and starts the stream of TPV (each GPS fix), SKY (each view of the satellites) and
ATT (each heading record); `?WATCH={"enable":false}` stops it; `?POLL;` answers the latest
TPV, SKY and ATT; `?VERSION;` and `?DEVICES;` as gpsd. As with gpsd, `?WATCH={"nmea":true}`
answers `"json":false` and streams pure NMEA ($GPRMC and $GPGGA of each fix, $HCHDT of each
heading); with `"json":true` as well a watcher gets both. Optionally every heading goes as a
$HCHDT datagram to a UDP target, for a real gpsd started with `gpsd udp://127.0.0.1:<port>`.

A slow client never holds the publisher back: each client has a bounded queue, and when it
is full the oldest line is dropped (counted in `stats`). `publish` may be called from any
thread (the daemon's estimator thread); the lines are sent from the server's event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from gyrogate.gpsd import protocol as gj
from gyrogate.gpsd.settings import GpsdSettings, parse_target
from gyrogate.log import get_logger
from gyrogate.records import GpsFix, HeadingRecord

log = get_logger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 2947
MAX_COMMAND_BYTES = 4096


@dataclass
class GpsdStats:
    clients: int = 0  # connected now
    connections: int = 0  # since start
    tpv_sent: int = 0
    sky_sent: int = 0
    att_sent: int = 0
    lines_dropped: int = 0  # a client's queue was full
    bad_commands: int = 0
    hdt_datagrams: int = 0


class _Client:
    def __init__(self, writer: asyncio.StreamWriter, queue_lines: int) -> None:
        self.writer = writer
        self.watching = False
        self.json = True
        self.nmea = False
        self.queue: deque[bytes] = deque()
        self.queue_lines = queue_lines
        self.ready = asyncio.Event()
        self.closed = False


class GpsdServer:
    """The server. Parameters:

    host, port: where to listen (default 127.0.0.1:2947; port 0 picks a free one, read
        `.port` after start).
    device_path: the DEVICE path clients see (default "gyrogate"; the GPS port is usual).
    hdt_udp: (host, port) to send each heading as a $HCHDT datagram to; None: not sent.
    queue_lines: lines a client may have waiting before the oldest is dropped (default 64).

    Use as `async with GpsdServer(...) as server:` or `await start()` / `await stop()`.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        device_path: str = gj.DRIVER,
        hdt_udp: tuple[str, int] | None = None,
        queue_lines: int = 64,
    ) -> None:
        self.host = host
        self.port = port
        self.device_path = device_path
        self.hdt_udp = hdt_udp
        self.queue_lines = queue_lines
        self.stats = GpsdStats()
        self._server: asyncio.base_events.Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._clients: set[_Client] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._udp: socket.socket | None = None
        self._started_unix_s = time.time()
        self._last_tpv: dict[str, Any] | None = None
        self._last_sky: dict[str, Any] | None = None
        self._last_att: dict[str, Any] | None = None
        self._sky_view: gj.SkyView | None = None
        self._previous_fix: GpsFix | None = None
        self._logged_udp_error = False

    @classmethod
    def from_settings(cls, settings: GpsdSettings, device_path: str = gj.DRIVER) -> GpsdServer:
        """The server of a [gpsd] section (the caller checks `settings.enabled`)."""
        hdt = parse_target(settings.hdt_udp) if settings.hdt_udp else None
        return cls(settings.host, settings.port, device_path=device_path, hdt_udp=hdt)

    # --- life cycle -----------------------------------------------------------------------

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._server = await asyncio.start_server(self._serve, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        if self.hdt_udp is not None:
            family = socket.AF_INET6 if ":" in self.hdt_udp[0] else socket.AF_INET
            self._udp = socket.socket(family, socket.SOCK_DGRAM)
            self._udp.setblocking(False)
        self._started_unix_s = time.time()
        log.info("gpsd.listening", host=self.host, port=self.port, hdt_udp=self.hdt_udp)

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            for client in list(self._clients):
                self._close_client(client)
            for task in list(self._tasks):
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            await self._server.wait_closed()
            self._server = None
        if self._udp is not None:
            self._udp.close()
            self._udp = None

    async def __aenter__(self) -> GpsdServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # --- publishing -----------------------------------------------------------------------

    def publish(
        self,
        fix: GpsFix | None = None,
        heading: HeadingRecord | None = None,
        sky: gj.SkyView | None = None,
    ) -> None:
        """Send a fix (as TPV, or RMC and GGA), the receiver's sky (as SKY; its DOPs and
        geoid separation also complete the TPV) and/or a heading record (as ATT, or $HCHDT)
        to the watchers. Thread-safe; does nothing before start()."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._publish(fix, heading, sky)
        else:
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._publish, fix, heading, sky)

    def _publish(
        self, fix: GpsFix | None, heading: HeadingRecord | None, sky: gj.SkyView | None
    ) -> None:
        lines: list[bytes] = []
        nmea: list[bytes] = []
        hdt: bytes | None = None
        if sky is not None:
            self._sky_view = sky
        if fix is not None:
            self._last_tpv = gj.tpv(
                fix, self.device_path, sky=self._sky_view, previous=self._previous_fix
            )
            self._previous_fix = fix
            lines.append(gj.encode(self._last_tpv))
            self.stats.tpv_sent += 1
            nmea = gj.nmea(fix, self._sky_view)
        if sky is not None:
            t_unix_s = fix.t_unix_s if fix is not None else None
            self._last_sky = gj.sky(sky, t_unix_s, self.device_path)
            lines.append(gj.encode(self._last_sky))
            self.stats.sky_sent += 1
        if heading is not None:
            self._last_att = gj.att(heading, self.device_path)
            lines.append(gj.encode(self._last_att))
            self.stats.att_sent += 1
            with contextlib.suppress(ValueError):  # no estimate yet: nothing to send
                hdt = gj.hchdt(heading.heading_deg)
        if hdt is not None:
            nmea.append(hdt)
        for client in self._clients:
            if client.watching:
                for line in lines if client.json else ():
                    self._queue(client, line)
                for line in nmea if client.nmea else ():
                    self._queue(client, line)
        if hdt is not None and self._udp is not None and self.hdt_udp is not None:
            try:
                self._udp.sendto(hdt, self.hdt_udp)
                self.stats.hdt_datagrams += 1
            except OSError as exc:
                if not self._logged_udp_error:
                    log.warning("gpsd.hdt_udp_failed", target=self.hdt_udp, error=str(exc))
                    self._logged_udp_error = True

    def _queue(self, client: _Client, line: bytes) -> None:
        if len(client.queue) >= client.queue_lines:
            client.queue.popleft()
            self.stats.lines_dropped += 1
        client.queue.append(line)
        client.ready.set()

    # --- one client -----------------------------------------------------------------------

    def _close_client(self, client: _Client) -> None:
        client.closed = True
        client.ready.set()
        with contextlib.suppress(Exception):
            client.writer.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        client = _Client(writer, self.queue_lines)
        self._clients.add(client)
        self.stats.clients += 1
        self.stats.connections += 1
        sender = asyncio.create_task(self._send_loop(client))
        try:
            self._queue(client, gj.encode(gj.version()))
            while not client.closed:
                try:
                    line = await reader.readuntil(b"\n")
                except asyncio.IncompleteReadError as exc:
                    if exc.partial.strip():
                        self._command(client, exc.partial)
                    break
                except asyncio.LimitOverrunError:
                    self.stats.bad_commands += 1
                    break
                if len(line) > MAX_COMMAND_BYTES:
                    self.stats.bad_commands += 1
                    break
                self._command(client, line)
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            self._clients.discard(client)
            self.stats.clients -= 1
            self._close_client(client)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
            self._tasks.discard(task)

    async def _send_loop(self, client: _Client) -> None:
        try:
            while not client.closed:
                await client.ready.wait()
                client.ready.clear()
                while client.queue:
                    client.writer.write(client.queue.popleft())
                await client.writer.drain()
        except (ConnectionError, OSError):
            self._close_client(client)

    def _command(self, client: _Client, raw: bytes) -> None:
        # Clients may send several commands on one line ("?WATCH={...};?POLL;").
        for part in raw.decode("ascii", "replace").replace("\r", "").split(";"):
            if not part.strip():
                continue
            try:
                name, args = gj.parse_command(part)
            except ValueError as exc:
                self.stats.bad_commands += 1
                self._queue(client, gj.encode(gj.error(str(exc))))
                continue
            for obj in self._answer(client, name, args):
                self._queue(client, gj.encode(obj))

    def _devices(self) -> dict[str, Any]:
        return gj.devices([gj.device(self.device_path, self._started_unix_s)])

    def _answer(self, client: _Client, name: str, args: dict[str, Any]) -> list[dict[str, Any]]:
        if name == "VERSION":
            return [gj.version()]
        if name == "DEVICES":
            return [self._devices()]
        if name == "WATCH":
            if "enable" in args:
                client.watching = bool(args["enable"])
            elif args:
                client.watching = True
            client.nmea = bool(args.get("nmea", client.nmea)) and client.watching
            if "json" in args:
                client.json = bool(args["json"])
            elif "nmea" in args:
                client.json = not client.nmea  # as gpsd: asking for NMEA alone means no JSON
            answer = gj.watch(client.watching, client.json, client.nmea)
            return [self._devices(), answer] if client.watching else [answer]
        if name == "POLL":
            return [
                {
                    "class": "POLL",
                    "time": gj.iso_time(time.time()),
                    "active": 1,
                    "tpv": [self._last_tpv] if self._last_tpv else [],
                    "att": [self._last_att] if self._last_att else [],
                    "sky": [self._last_sky] if self._last_sky else [],
                }
            ]
        self.stats.bad_commands += 1
        return [gj.error(f"Unrecognized request '{name}'")]


def run_in_thread(server: GpsdServer) -> tuple[threading.Thread, asyncio.AbstractEventLoop]:
    """Run `server` on its own event loop in a daemon thread (for a caller without asyncio);
    returns once it listens. Stop with `asyncio.run_coroutine_threadsafe(server.stop(), loop)`
    then `loop.call_soon_threadsafe(loop.stop)`."""
    loop = asyncio.new_event_loop()
    started = threading.Event()
    failure: list[BaseException] = []

    def main() -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(server.start())
        except BaseException as exc:
            failure.append(exc)
            started.set()
            return
        started.set()
        loop.run_forever()
        loop.close()

    thread = threading.Thread(target=main, name="gpsd-server", daemon=True)
    thread.start()
    started.wait()
    if failure:
        raise failure[0]
    return thread, loop
