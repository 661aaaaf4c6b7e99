"""The asyncio AT engine of the LEON-G100: one command in flight, URCs dispatched meanwhile.

The engine reads the serial port's file descriptor from the event loop (`loop.add_reader`),
splits the stream with the pure ResponseFramer and routes each line: intermediate responses
and length-sliced payloads to the command in flight, its final result code (OK, ERROR,
+CME ERROR) ends it, unsolicited result codes go to the registered URC handlers whenever
they arrive. A command that gets no final result within its timeout (at.timeout_for,
overridable per prefix) raises AtTimeout; input is then discarded for a short quiet period
so that a late reply is not taken for the answer to the next command. Finals and responses
that arrive with no command in flight are counted (`stats.stray_lines`) and dropped; bytes
the framer could not frame are counted in `stats.garbage_bytes`; replies the modem cannot
have sent (a +USORD length beyond the socket API's limit, a payload without its closing
quote) are dropped, counted (`status()["malformed"]`) and logged once with the reply.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from gyrogate.drivers.leon_g100.at import (
    DEFAULT_TIMEOUTS_S,
    Line,
    LineKind,
    ResponseFramer,
    timeout_for,
)
from gyrogate.errors import GyrogateError
from gyrogate.log import get_logger

log = get_logger(__name__)

UrcHandler = Callable[[str], None]


class FileLike(Protocol):
    """What the engine needs of a port: its file descriptor (pyserial's Serial has one)."""

    def fileno(self) -> int: ...


class AtError(GyrogateError):
    """A command that did not end in OK."""

    def __init__(self, command: str, reason: str) -> None:
        super().__init__(f"{command}: {reason}")
        self.command = command
        self.reason = reason


class AtCommandError(AtError):
    """The modem answered ERROR or +CME ERROR: <text> (`reason`)."""


class AtTimeout(AtError):
    """No final result code within the command's timeout."""


class AtClosed(AtError):
    """The serial port is gone (closed, unplugged)."""


@dataclass(frozen=True, slots=True)
class Response:
    command: str
    lines: tuple[Line, ...]
    final: str

    def info(self, prefix: str) -> str:
        """The first intermediate line starting with `prefix`; ValueError if none."""
        for line in self.lines:
            if line.kind is LineKind.INFO and line.text.startswith(prefix):
                return line.text
        raise ValueError(f"{self.command}: no {prefix!r} line in {self.lines!r}")

    def data(self) -> Line:
        for line in self.lines:
            if line.kind is LineKind.DATA:
                return line
        raise ValueError(f"{self.command}: no payload in the response")


@dataclass(slots=True)
class EngineStats:
    commands: int = 0
    errors: int = 0
    timeouts: int = 0
    urcs: int = 0
    stray_lines: int = 0  # finals or responses with no command in flight
    discarded_bytes: int = 0  # read during a quiet period after a timeout
    bytes_in: int = 0
    bytes_out: int = 0
    by_urc: dict[str, int] = field(default_factory=dict)


class AtEngine:
    """AT commands over an open pyserial port (or anything with fileno()).

    port: the serial port (its file descriptor is read and written non-blocking).
    timeouts_s: command-prefix -> timeout (s) overrides of at.DEFAULT_TIMEOUTS_S.
    quiet_after_timeout_s: input discarded this long after a timeout (s), default 0.3.
    prompt_timeout_s: wait for the `@` of AT+USOWR (s), default 5.
    """

    def __init__(
        self,
        port: FileLike,
        *,
        timeouts_s: dict[str, float] | None = None,
        quiet_after_timeout_s: float = 0.3,
        prompt_timeout_s: float = 5.0,
    ) -> None:
        self.port = port
        self._fd = port.fileno()
        self.timeouts_s = {**DEFAULT_TIMEOUTS_S, **(timeouts_s or {})}
        self.quiet_after_timeout_s = quiet_after_timeout_s
        self.prompt_timeout_s = prompt_timeout_s
        self.framer = ResponseFramer()
        self.stats = EngineStats()
        self._handlers: list[UrcHandler] = []
        self._lock = asyncio.Lock()
        self._lines: list[Line] = []
        self._final: asyncio.Future[str] | None = None
        self._prompt: asyncio.Future[None] | None = None
        self._quiet_until = 0.0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self._logged_stray = False
        self._logged_malformed = False
        self._command = ""

    # --- life cycle ---------------------------------------------------------------------

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        os.set_blocking(self._fd, False)
        self._loop.add_reader(self._fd, self._on_readable)

    async def close(self) -> None:
        if self._loop is not None and not self._closed:
            with contextlib.suppress(ValueError, OSError):  # the port's fd already closed
                self._loop.remove_reader(self._fd)
        self._closed = True
        self._fail_pending(AtClosed("(engine)", "closed"))

    async def __aenter__(self) -> AtEngine:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def on_urc(self, handler: UrcHandler) -> None:
        """Call handler(text) for every URC line (from the event loop; must not block)."""
        self._handlers.append(handler)

    def status(self) -> dict[str, Any]:
        return {
            "commands": self.stats.commands,
            "errors": self.stats.errors,
            "timeouts": self.stats.timeouts,
            "urcs": self.stats.urcs,
            "stray_lines": self.stats.stray_lines,
            "malformed": self.framer.malformed,
            "garbage_bytes": self.framer.garbage_bytes + self.stats.discarded_bytes,
            "bytes_in": self.stats.bytes_in,
            "bytes_out": self.stats.bytes_out,
        }

    # --- commands -----------------------------------------------------------------------

    async def command(self, command: str, timeout_s: float | None = None) -> Response:
        """Send one command line and wait for its final result code."""
        async with self._lock:
            return await self._run(command, None, timeout_s)

    async def write_binary(
        self, command: str, payload: bytes, timeout_s: float | None = None
    ) -> Response:
        """A command answered by the `@` prompt, then `payload` raw (AT+USOWR)."""
        async with self._lock:
            return await self._run(command, payload, timeout_s)

    async def _run(self, command: str, payload: bytes | None, timeout_s: float | None) -> Response:
        if self._closed:
            raise AtClosed(command, "engine closed")
        loop = asyncio.get_running_loop()
        wait_quiet = self._quiet_until - loop.time()
        if wait_quiet > 0:
            await asyncio.sleep(wait_quiet)
        timeout = timeout_s if timeout_s is not None else timeout_for(command, self.timeouts_s)
        self.stats.commands += 1
        self._command = command
        self._lines = []
        self._final = loop.create_future()
        self.framer.begin(command)
        try:
            if payload is not None:
                self._prompt = loop.create_future()
                self.framer.expect_prompt = True
                await self._write(command.encode("ascii") + b"\r")
                waiting: set[asyncio.Future[Any]] = {self._prompt, self._final}
                done, _ = await asyncio.wait(
                    waiting,
                    timeout=min(timeout, self.prompt_timeout_s),
                    return_when=asyncio.FIRST_COMPLETED,
                )
                if not done:
                    raise AtTimeout(command, "no @ prompt")
                if self._final.done():
                    # a final result before the prompt: the modem refused the write
                    return self._finish(command)
                self._prompt.result()
                await self._write(payload)
            else:
                await self._write(command.encode("ascii") + b"\r")
            try:
                await asyncio.wait_for(asyncio.shield(self._final), timeout)
            except TimeoutError:
                raise AtTimeout(command, f"no final result within {timeout:g} s") from None
            return self._finish(command)
        except AtTimeout:
            self.stats.timeouts += 1
            self._quiet_until = loop.time() + self.quiet_after_timeout_s
            # A reply cut short (or a corrupt payload length) must not frame the next one.
            self.framer.resync()
            raise
        finally:
            self.framer.command_in_flight = None
            self.framer.expect_prompt = False
            self._final = None
            self._prompt = None

    def _finish(self, command: str) -> Response:
        final = self._final.result()  # type: ignore[union-attr]
        response = Response(command, tuple(self._lines), final)
        if final != "OK":
            self.stats.errors += 1
            reason = final.split(":", 1)[1].strip() if ":" in final else final
            raise AtCommandError(command, reason)
        return response

    async def _write(self, data: bytes) -> None:
        view = memoryview(data)
        loop = asyncio.get_running_loop()
        while view:
            try:
                n = os.write(self._fd, view)
            except BlockingIOError:
                ready = loop.create_future()
                loop.add_writer(self._fd, _set_done, ready)
                try:
                    await ready
                finally:
                    loop.remove_writer(self._fd)
                continue
            except OSError as exc:
                raise AtClosed("(write)", str(exc)) from exc
            self.stats.bytes_out += n
            view = view[n:]

    # --- input --------------------------------------------------------------------------

    def _on_readable(self) -> None:
        try:
            chunk = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.EBADF):
                log.warning("leon.port_gone", error=str(exc))
                self._loop.remove_reader(self._fd)  # type: ignore[union-attr]
                self._closed = True
                self._fail_pending(AtClosed("(read)", str(exc)))
                return
            raise
        if not chunk:
            return
        self.stats.bytes_in += len(chunk)
        if self._quiet_until and self._loop.time() < self._quiet_until:  # type: ignore[union-attr]
            self.stats.discarded_bytes += len(chunk)
            return
        malformed_before = self.framer.malformed
        for line in self.framer.feed(chunk):
            self._dispatch(line)
        if self.framer.malformed != malformed_before and not self._logged_malformed:
            self._logged_malformed = True
            log.warning(
                "leon.malformed_reply",
                reply=self.framer.last_malformed.decode("ascii", "backslashreplace"),
                command=self._command or None,
                note="dropped and counted in status 'malformed'; logged once",
            )

    def _dispatch(self, line: Line) -> None:
        kind = line.kind
        if kind is LineKind.URC:
            self.stats.urcs += 1
            key = line.text.split(":", 1)[0]
            self.stats.by_urc[key] = self.stats.by_urc.get(key, 0) + 1
            for handler in self._handlers:
                try:
                    handler(line.text)
                except Exception:
                    # Broad on purpose: a handler is the caller's code, and its bug must not
                    # stop the reader that serves every command; logged with its traceback.
                    log.exception("leon.urc_handler_failed", urc=line.text)
            return
        if kind is LineKind.PROMPT:
            if self._prompt is not None and not self._prompt.done():
                self._prompt.set_result(None)
            return
        if self._final is None or self._final.done():
            self.stats.stray_lines += 1
            if not self._logged_stray:
                self._logged_stray = True
                log.warning("leon.stray_line", text=line.text[:60], note="logged once")
            return
        if kind in (LineKind.FINAL_OK, LineKind.FINAL_ERROR):
            self._final.set_result(line.text)
        else:
            self._lines.append(line)

    def _fail_pending(self, exc: Exception) -> None:
        for fut in (self._final, self._prompt):
            if fut is not None and not fut.done():
                fut.set_exception(exc)
                fut.exception()  # retrieved here: the waiter, if any, still gets it


def _set_done(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)
