"""Logging through structlog, configured once per process.

JSON lines when stderr is not a terminal (journald, CI), readable console lines otherwise.
"""

from __future__ import annotations

import logging
import sys
import threading
import time

import structlog

_configured = False


def configure_logging(level: str = "info", json_lines: bool | None = None) -> None:
    """Configure structlog and the stdlib root logger; later calls only change the level."""
    global _configured
    level_no = logging.getLevelNamesMapping()[level.upper()]
    if json_lines is None:
        json_lines = not sys.stderr.isatty()
    renderer = (
        structlog.processors.JSONRenderer()
        if json_lines
        else structlog.dev.ConsoleRenderer(colors=sys.stderr.isatty())
    )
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
