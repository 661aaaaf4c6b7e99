"""A SOCKS5 server on 127.0.0.1 that carries each connection over the modem (or the OS).

paho-mqtt (`proxy_set`) and the HTTP client connect through it unmodified; a client asking
for a host name gets it resolved on the far side (AT+UDNSRN through the modem), so TLS keeps
the real server name for SNI and certificate checks. Only CONNECT with no authentication is
served, and only to loopback clients: anything else is refused at accept, so the bridge can
never become an open relay onto the vehicle's paid link even if it is bound elsewhere.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import socket
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from gyrogate.errors import GyrogateError
from gyrogate.log import get_logger

if TYPE_CHECKING:
    from gyrogate.drivers.leon_g100.modem import Modem

log = get_logger(__name__)


class Stream(Protocol):
    async def read(self, max_bytes: int = 65536) -> bytes: ...
    async def write(self, data: bytes) -> None: ...
    async def close(self) -> None: ...


class Connector(Protocol):
    async def open(self, host: str, port: int) -> Stream: ...


class DirectStream:
    """An OS TCP connection with the Stream interface."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._r, self._w = reader, writer

    async def read(self, max_bytes: int = 65536) -> bytes:
        return await self._r.read(max_bytes)

    async def write(self, data: bytes) -> None:
        self._w.write(data)
        await self._w.drain()

    async def close(self) -> None:
        self._w.close()
        with contextlib.suppress(OSError):  # the peer reset it: closed all the same
            await self._w.wait_closed()


class DirectConnector:
    """`direct` mode: the operating system's network (Ethernet, Wi-Fi, a PPP link)."""

    def __init__(self, timeout_s: float = 30.0) -> None:
        self.timeout_s = timeout_s

    async def open(self, host: str, port: int) -> Stream:
        r, w = await asyncio.wait_for(asyncio.open_connection(host, port), self.timeout_s)
        return DirectStream(r, w)


class ModemConnector:
    """Connections over the modem's sockets; a connect waits up to online_timeout_s (s) for
    the modem to come online, so that an attempt made during a reconnection goes through
    as soon as the link is back."""

    def __init__(self, modem: Modem, online_timeout_s: float = 30.0) -> None:
        self.modem = modem
        self.online_timeout_s = online_timeout_s

    async def open(self, host: str, port: int) -> Stream:
        if not await self.modem.wait_online(self.online_timeout_s):
            raise ConnectionError(f"modem not online ({self.modem.state.value})")
        return await self.modem.sockets.open(host, port)


def is_loopback(peer: tuple[str | int, ...] | None) -> bool:
    """True for a 127.0.0.0/8 or ::1 peer (IPv4-mapped IPv6 included)."""
    if not peer:
        return False
    try:
        addr = ipaddress.ip_address(peer[0])
    except ValueError:
        return False
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped
    return addr.is_loopback


@dataclass(slots=True)
class Socks5Stats:
    accepted: int = 0
    refused_peers: int = 0
    bad_requests: int = 0
    connect_failures: int = 0
    active: int = 0
    bytes_up: int = 0
    bytes_down: int = 0


# SOCKS5 reply codes (RFC 1928)
REP_OK, REP_FAILURE, REP_NOT_ALLOWED, REP_NET_UNREACHABLE = 0, 1, 2, 3
REP_HOST_UNREACHABLE, REP_REFUSED, REP_CMD_UNSUPPORTED, REP_ATYP_UNSUPPORTED = 4, 5, 7, 8


class Socks5Server:
    """SOCKS5 (CONNECT, no auth) on host:port, relaying through `connector`.

    host: listening address, default 127.0.0.1. port: 0 picks a free one (see `.port`).
    handshake_timeout_s: a client that does not finish its request in time is dropped (s).
    """

    def __init__(
        self,
        connector: Connector,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        handshake_timeout_s: float = 10.0,
    ) -> None:
        self.connector = connector
        self.host = host
        self.port = port
        self.handshake_timeout_s = handshake_timeout_s
        self.stats = Socks5Stats()
        self._server: asyncio.base_events.Server | None = None
        self._tasks: set[asyncio.Future[None]] = set()  # relay halves
        self._writers: set[asyncio.StreamWriter] = set()

    async def __aenter__(self) -> Socks5Server:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._handle, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            # Cancelling a handler task itself trips asyncio's stream callback (3.11): end
            # the relays and the client connections instead, and let the handlers return.
            for t in list(self._tasks):
                t.cancel()
            for w in list(self._writers):
                w.close()
            for _ in range(100):
                if not self._writers:
                    break
                await asyncio.sleep(0.02)
            await self._server.wait_closed()
            self._server = None

    def status(self) -> dict[str, int]:
        s = self.stats
        return {
            "port": self.port,
            "accepted": s.accepted,
            "refused_peers": s.refused_peers,
            "bad_requests": s.bad_requests,
            "connect_failures": s.connect_failures,
            "active": s.active,
            "bytes_up": s.bytes_up,
            "bytes_down": s.bytes_down,
        }

    def accept_peer(self, peer: tuple[str | int, ...] | None) -> bool:
        """The peer check of the accept path: loopback clients only."""
        if is_loopback(peer):
            return True
        self.stats.refused_peers += 1
        log.warning("socks.refused_peer", peer=str(peer))
        return False

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.add(writer)
        try:
            if not self.accept_peer(writer.get_extra_info("peername")):
                return
            self.stats.accepted += 1
            try:
                host, port = await asyncio.wait_for(
                    self._handshake(reader, writer), self.handshake_timeout_s
                )
            except (TimeoutError, ValueError, asyncio.IncompleteReadError) as exc:
                self.stats.bad_requests += 1
                log.info("socks.bad_request", error=str(exc))
                return
            try:
                remote = await self.connector.open(host, port)
            except (OSError, TimeoutError, ValueError, GyrogateError) as exc:
                # The OS's refusals and timeouts; the modem's: not online, DNS, a socket
                # error, a host name it cannot be sent. Counted and answered to the client.
                self.stats.connect_failures += 1
                log.info("socks.connect_failed", host=host, port=port, error=str(exc))
                code = REP_REFUSED if "refused" in str(exc) else REP_HOST_UNREACHABLE
                writer.write(_reply(code))
                with contextlib.suppress(OSError):  # the client left before the answer
                    await writer.drain()
                return
            writer.write(_reply(REP_OK))
            await writer.drain()
            self.stats.active += 1
            try:
                await self._relay(reader, writer, remote)
            finally:
                self.stats.active -= 1
                with contextlib.suppress(OSError):  # the far side reset it first
                    await remote.close()
        except (ConnectionError, OSError):
            pass
        except asyncio.CancelledError:
            # The handler is the task's last frame: ending quietly is what cancelling asks,
            # and asyncio's stream callback (3.11) logs a cancelled handler as an error.
            pass
        finally:
            writer.close()
            with contextlib.suppress(OSError):  # the client reset it first
                await writer.wait_closed()
            self._writers.discard(writer)

    async def _handshake(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> tuple[str, int]:
        ver, nmethods = await reader.readexactly(2)
        if ver != 5:
            raise ValueError(f"SOCKS version {ver}")
        methods = await reader.readexactly(nmethods)
        if 0 not in methods:
            writer.write(b"\x05\xff")
            await writer.drain()
            raise ValueError("client offers no 'no authentication' method")
        writer.write(b"\x05\x00")
        await writer.drain()
        ver, cmd, _rsv, atyp = await reader.readexactly(4)
        if ver != 5 or cmd != 1:
            writer.write(_reply(REP_CMD_UNSUPPORTED))
            await writer.drain()
            raise ValueError(f"SOCKS command {cmd} not supported")
        if atyp == 1:
            host = socket.inet_ntoa(await reader.readexactly(4))
        elif atyp == 3:
            (n,) = await reader.readexactly(1)
            host = (await reader.readexactly(n)).decode("ascii", "replace")
        elif atyp == 4:
            host = socket.inet_ntop(socket.AF_INET6, await reader.readexactly(16))
        else:
            writer.write(_reply(REP_ATYP_UNSUPPORTED))
            await writer.drain()
            raise ValueError(f"address type {atyp}")
        (port,) = struct.unpack(">H", await reader.readexactly(2))
        return host, port

    async def _relay(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, remote: Stream
    ) -> None:
        async def up() -> None:
            while data := await reader.read(4096):
                self.stats.bytes_up += len(data)
                await remote.write(data)

        async def down() -> None:
            while data := await remote.read(65536):
                self.stats.bytes_down += len(data)
                writer.write(data)
                await writer.drain()

        tasks = [asyncio.ensure_future(up()), asyncio.ensure_future(down())]
        self._tasks.update(tasks)
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                # Each half ends cancelled (just above) or with its connection reset by
                # either side: the relay is over both ways, and the handler closes the rest.
                with contextlib.suppress(asyncio.CancelledError, OSError):
                    await t
            self._tasks.difference_update(tasks)


def _reply(code: int) -> bytes:
    return bytes([5, code, 0, 1, 0, 0, 0, 0, 0, 0])
