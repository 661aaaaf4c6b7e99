"""TCP sockets of the LEON-G100's internal IP stack, as asyncio byte streams.

Writes go out in AT+USOWR chunks of at most 1024 bytes, one at a time; the modem answers
with how many bytes it took (`+USOWR: <s>,<n>`), and a chunk it took only in part is retried
after `busy_wait_s`, so a full modem buffer slows the writer down instead of losing bytes.
Reads are driven by the +UUSORD URC: the bytes announced are fetched with AT+USORD (sliced by
length: payloads may hold quotes, CR, LF, NUL) into the socket's buffer. +UUSOCL marks the
end of the stream once the buffered bytes are read. A command that fails on a socket asks
AT+USOER and raises SocketError with the errno mapped to text.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Coroutine
from dataclasses import dataclass
from typing import Any

from gyrogate.drivers.leon_g100 import at
from gyrogate.drivers.leon_g100.engine import AtEngine, AtError
from gyrogate.errors import GyrogateError
from gyrogate.log import get_logger

log = get_logger(__name__)


class SocketError(GyrogateError, OSError):
    """A modem socket failed; `errno` from AT+USOER where the modem gave one."""


@dataclass(slots=True)
class SocketStats:
    opened: int = 0
    closed_by_network: int = 0
    errors: int = 0
    bytes_written: int = 0
    bytes_read: int = 0
    writes: int = 0
    partial_writes: int = 0


class ModemSocket:
    """One connected TCP socket of the modem."""

    def __init__(self, owner: ModemSockets, socket_id: int) -> None:
        self.owner = owner
        self.id = socket_id
        self._rx = bytearray()
        self._rx_event = asyncio.Event()
        self.remote_closed = False
        self.closed = False
        self.error: str | None = None
        self._pending_read = 0
        self._reading = False

    async def read(self, max_bytes: int = 65536) -> bytes:
        """Up to max_bytes; b"" at the end of the stream (closed by the peer or the network)."""
        while not self._rx:
            if self.closed or self.remote_closed:
                return b""
            self._rx_event.clear()
            await self._rx_event.wait()
        data = bytes(self._rx[:max_bytes])
        del self._rx[:max_bytes]
        return data

    async def write(self, data: bytes) -> None:
        await self.owner._write(self, data)

    async def close(self) -> None:
        await self.owner._close(self)

    def _wake(self) -> None:
        self._rx_event.set()


class ModemSockets:
    """The modem's socket table over an AtEngine.

    keepalive_s: TCP keep-alive idle time set on each socket with AT+USOSO (s); 0 leaves the
        modem's default. A modem that refuses the option keeps working without it.
    busy_wait_s: pause before retrying a write the modem took only in part (s), default 0.1.
    """

    def __init__(self, engine: AtEngine, *, keepalive_s: float = 60.0, busy_wait_s: float = 0.1):
        self.engine = engine
        self.keepalive_s = keepalive_s
        self.busy_wait_s = busy_wait_s
        self.stats = SocketStats()
        self._sockets: dict[int, ModemSocket] = {}
        self._keepalive_supported: bool | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        engine.on_urc(self._on_urc)

    # --- public ------------------------------------------------------------------------

    async def resolve(self, host: str) -> str:
        """IPv4 address of host through the modem's DNS (AT+UDNSRN); addresses pass through."""
        at.check_host(host)
        if at._IPV4.match(host):
            return host
        response = await self.engine.command(at.cmd_dns(host))
        return at.parse_dns(response.info("+UDNSRN:"))

    async def open(self, host: str, port: int) -> ModemSocket:
        """A connected TCP socket to host:port (host resolved through the modem)."""
        ip = await self.resolve(host)
        response = await self.engine.command(at.cmd_socket_create(tcp=True))
        sock = ModemSocket(self, at.parse_usocr(response.info("+USOCR:")))
        self._sockets[sock.id] = sock
        try:
            await self._set_keepalive(sock.id)
            try:
                await self.engine.command(at.cmd_socket_connect(sock.id, ip, port))
            except AtError as exc:
                raise await self._socket_error(sock, f"connect to {host}:{port}", exc) from exc
        except BaseException:
            self._sockets.pop(sock.id, None)
            # Best effort on the way out: the error being raised is the one that counts.
            with contextlib.suppress(AtError):
                await self.engine.command(at.cmd_socket_close(sock.id))
            raise
        self.stats.opened += 1
        return sock

    def invalidate_all(self, reason: str) -> None:
        """The network dropped everything (PDP context lost, modem reset): end every stream."""
        for sock in list(self._sockets.values()):
            sock.error = reason
            sock.remote_closed = True
            sock._wake()
        self._sockets.clear()

    def status(self) -> dict[str, object]:
        return {
            "open": sorted(self._sockets),
            "opened": self.stats.opened,
            "closed_by_network": self.stats.closed_by_network,
            "errors": self.stats.errors,
            "bytes_written": self.stats.bytes_written,
            "bytes_read": self.stats.bytes_read,
            "partial_writes": self.stats.partial_writes,
            "keepalive": self._keepalive_supported,
        }

    # --- internals ---------------------------------------------------------------------

    async def _set_keepalive(self, socket_id: int) -> None:
        if self.keepalive_s <= 0 or self._keepalive_supported is False:
            return
        try:
            await self.engine.command(at.cmd_socket_keepalive_enable(socket_id))
            await self.engine.command(
                at.cmd_socket_keepalive(socket_id, int(self.keepalive_s * 1000))
            )
            self._keepalive_supported = True
        except at.UnsafeParameter:
            self._keepalive_supported = False
        except AtError as exc:
            self._keepalive_supported = False
            log.info("leon.keepalive_unsupported", reason=exc.reason)

    async def _socket_error(self, sock: ModemSocket, what: str, exc: AtError) -> SocketError:
        self.stats.errors += 1
        code = None
        with contextlib.suppress(AtError, ValueError):
            code = at.parse_usoer((await self.engine.command("AT+USOER")).info("+USOER:"))
        text = at.socket_error_text(code) if code else exc.reason
        sock.error = text
        return SocketError(code or 0, f"socket {sock.id}: {what}: {text}")

    async def _write(self, sock: ModemSocket, data: bytes) -> None:
        view = memoryview(data)
        while view:
            if sock.closed or sock.remote_closed:
                raise SocketError(107, f"socket {sock.id}: {sock.error or 'closed'}")
            chunk = bytes(view[: at.MAX_WRITE_BYTES])
            try:
                response = await self.engine.write_binary(
                    at.cmd_socket_write(sock.id, len(chunk)), chunk
                )
                _, taken = at.parse_usowr(response.info("+USOWR:"))
            except AtError as exc:
                raise await self._socket_error(sock, "write", exc) from exc
            except ValueError as exc:
                raise SocketError(0, f"socket {sock.id}: bad write answer: {exc}") from exc
            self.stats.writes += 1
            self.stats.bytes_written += taken
            view = view[taken:]
            if taken < len(chunk):
                self.stats.partial_writes += 1
                await asyncio.sleep(self.busy_wait_s)

    async def _close(self, sock: ModemSocket) -> None:
        if sock.closed:
            return
        sock.closed = True
        sock._wake()
        if self._sockets.get(sock.id) is sock:
            del self._sockets[sock.id]
            with contextlib.suppress(AtError):
                await self.engine.command(at.cmd_socket_close(sock.id))

    def _on_urc(self, text: str) -> None:
        if not text.startswith(("+UUSORD:", "+UUSOCL:")):
            return
        try:
            socket_id, length = at.parse_urc_socket(text)
        except ValueError:
            return
        sock = self._sockets.get(socket_id)
        if sock is None:
            return
        if text.startswith("+UUSOCL:"):
            self.stats.closed_by_network += 1
            # Bytes announced before the close are still fetched; the end comes after them.
            self._spawn(self._closed_by_network(sock))
            return
        sock._pending_read = max(sock._pending_read, length or 0)
        if not sock._reading:
            self._spawn(self._drain(sock))

    async def _closed_by_network(self, sock: ModemSocket) -> None:
        while sock._reading:
            await asyncio.sleep(0.01)
        sock.remote_closed = True
        sock.error = sock.error or "closed by the network"
        if self._sockets.get(sock.id) is sock:
            del self._sockets[sock.id]
            # The modem keeps the socket allocated until the host closes it.
            with contextlib.suppress(AtError):
                await self.engine.command(at.cmd_socket_close(sock.id))
        sock._wake()

    async def _drain(self, sock: ModemSocket) -> None:
        sock._reading = True
        try:
            while sock._pending_read > 0 and not sock.closed:
                want = min(sock._pending_read, at.MAX_READ_BYTES)
                try:
                    response = await self.engine.command(at.cmd_socket_read(sock.id, want))
                    _, data = at.parse_usord(response.data())
                except (AtError, ValueError) as exc:
                    log.warning("leon.read_failed", socket=sock.id, error=str(exc))
                    self.stats.errors += 1
                    sock._pending_read = 0
                    break
                if not data:
                    sock._pending_read = 0
                    break
                sock._pending_read = max(0, sock._pending_read - len(data))
                self.stats.bytes_read += len(data)
                sock._rx += data
                sock._wake()
        finally:
            sock._reading = False

    def _spawn(self, coro: Coroutine[Any, Any, None]) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
