"""Logging through structlog, configured once per process.

Under systemd, with stderr connected to the journal, each event goes to journald natively, as
fields of its own (GYROGATE_EVENT, GYROGATE_<KEY>, PRIORITY by level), so `journalctl -o
json` and `journalctl GYROGATE_EVENT=...` see them. Otherwise JSON lines when stderr is not a
terminal (CI, a pipe), readable console lines on a terminal.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

import structlog

from gyrogate.settings import setting


@dataclass(frozen=True)
class LogSettings:
    """The [log] section."""

    level: Literal["debug", "info", "warning", "error"] = setting(
        "info", doc="log level", live=True
    )


_configured = False


def configure_logging(level: str = "info", json_lines: bool | None = None) -> None:
    """Configure structlog and the stdlib root logger; later calls only change the level."""
    global _configured
    level_no = logging.getLevelNamesMapping()[level.upper()]
    if json_lines is None:
        json_lines = not sys.stderr.isatty()
    renderer: Any = (
        structlog.processors.JSONRenderer()
        if json_lines
        else structlog.dev.ConsoleRenderer(colors=sys.stderr.isatty())
    )
    if json_lines and stderr_is_journal():
        renderer = JournalRenderer(fallback=renderer)
    from gyrogate.secrets import redact_secrets

    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info,
            # Last before rendering: it sees the formatted exception text too.
            redact_secrets,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(level_no),
        # sys.stderr looked up at each call: it may be replaced after configuration
        # (pytest's capture, a daemon redirecting its output).
        logger_factory=lambda *args: structlog.PrintLogger(file=sys.stderr),
        cache_logger_on_first_use=False,
    )
    logging.basicConfig(level=level_no, stream=sys.stderr, format="%(name)s %(message)s")
    _configured = True


def get_logger(name: str) -> structlog.typing.FilteringBoundLogger:
    if not _configured:
        configure_logging()
    return structlog.get_logger(name)


JOURNAL_SOCKET = "/run/systemd/journal/socket"
# syslog(3) priorities by structlog level.
PRIORITIES = {"debug": 7, "info": 6, "warning": 4, "warn": 4, "error": 3, "critical": 2}


def stderr_is_journal() -> bool:
    """systemd's test (sd_journal_stream_fd(3)): $JOURNAL_STREAM names stderr's device:inode."""
    stream = os.environ.get("JOURNAL_STREAM", "")
    try:
        st = os.fstat(sys.stderr.fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return stream == f"{st.st_dev}:{st.st_ino}"


def journal_fields(event_dict: dict[str, Any]) -> list[tuple[str, str]]:
    """(name, value) pairs for journald: MESSAGE, PRIORITY, SYSLOG_IDENTIFIER and one
    GYROGATE_<KEY> per key of the event (values that are not strings as JSON)."""
    event = dict(event_dict)
    level = str(event.pop("level", "info"))
    name = str(event.pop("event", ""))
    event.pop("timestamp", None)  # journald stamps every entry itself
    rest = " ".join(f"{k}={_text(v)}" for k, v in event.items())
    fields = [
        ("MESSAGE", f"{name} {rest}".strip()),
        ("PRIORITY", str(PRIORITIES.get(level, 6))),
        ("SYSLOG_IDENTIFIER", "gyrogate"),
        ("GYROGATE_EVENT", name),
        ("GYROGATE_LEVEL", level),
    ]
    for key, value in event.items():
        field = "GYROGATE_" + re.sub(r"[^A-Z0-9_]", "_", str(key).upper())
        fields.append((field[:64], _text(value)))
    return fields


def _text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, default=str)


def journal_datagram(fields: list[tuple[str, str]]) -> bytes:
    """journald's native protocol: KEY=value lines; a value with a newline as KEY, newline,
    64-bit little-endian length, the bytes, newline."""
    out = bytearray()
    for key, value in fields:
        data = value.encode("utf-8", "replace")
        if b"\n" in data:
            out += key.encode() + b"\n" + struct.pack("<Q", len(data)) + data + b"\n"
        else:
            out += key.encode() + b"=" + data + b"\n"
    return bytes(out)


class JournalRenderer:
    """The last processor: sends the event to journald and drops it; when the journal cannot
    take it (no socket, a datagram too large), the fallback renders it for stderr."""

    def __init__(self, fallback: Any, address: str = JOURNAL_SOCKET) -> None:
        self.fallback = fallback
        self.address = address
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        # The event loop logs too: a journald that does not keep up costs a stderr line, not
        # a stall.
        self._sock.setblocking(False)

    def __call__(self, logger: Any, method_name: str, event_dict: Any) -> Any:
        try:
            self._sock.sendto(journal_datagram(journal_fields(event_dict)), self.address)
        except OSError:
            return self.fallback(logger, method_name, event_dict)
        raise structlog.DropEvent


class RepeatLimiter:
    """Log an event the first time it happens, then only count its repeats, and log a summary
    line (`repeated`: how many since the last line) at most every `interval_s`.

    A failure that repeats at the block rate (a full disk at 20 blocks a second) is then one
    line and a summary a minute, not a line per block. Events are told apart by name (and an
    optional key). Thread-safe: the storage thread and the event loop share one.
    """

    def __init__(self, logger, interval_s: float = 60.0, clock=time.monotonic) -> None:
        self._log = logger
        self.interval_s = interval_s
        self._clock = clock
        self._lock = threading.Lock()
        # (event, key) -> [monotonic time of the last line, repeats since, level, fields]
        self._seen: dict[tuple[str, str], list] = {}

    def log(self, level: str, event: str, key: str = "", **fields) -> bool:
        """Log `event` at `level` (warning, error, ...) now, or count it; True when a line
        was written."""
        now = self._clock()
        with self._lock:
            seen = self._seen.get((event, key))
            if seen is None:
                self._seen[(event, key)] = [now, 0, level, fields]
                summary = None
            else:
                seen[1] += 1
                seen[3] = fields
                if now - seen[0] < self.interval_s:
                    return False
                summary = seen[1]
                seen[0], seen[1] = now, 0
        if summary is None:
            getattr(self._log, level)(event, **fields)
        else:
            self._summary(event, summary, level, fields)
        return True

    def _summary(self, event: str, count: int, level: str, fields: dict) -> None:
        getattr(self._log, level)(event, repeated=count, interval_s=self.interval_s, **fields)

    def resolve(self, event: str, key: str = "") -> None:
        """The condition behind `event` is over: log its unsummarised repeats, if any, and
        forget it, so that a new occurrence is logged at once."""
        with self._lock:
            seen = self._seen.pop((event, key), None)
        if seen is not None and seen[1]:
            self._summary(event, *seen[1:])

    def flush(self) -> None:
        """Log the repeats not yet summarised (at a stop), and forget every event, so that
        the next occurrence is logged at once again."""
        with self._lock:
            pending = [(ev, s) for (ev, _key), s in self._seen.items() if s[1]]
            self._seen.clear()
        for event, seen in pending:
            self._summary(event, *seen[1:])
