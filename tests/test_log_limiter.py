"""RepeatLimiter: a repeated failure is one line, then a summary per interval (a fake clock:
nothing here depends on how fast the machine runs)."""

from __future__ import annotations

import structlog

from gyrogate.log import RepeatLimiter, get_logger


class Clock:
    def __init__(self) -> None:
        self.t_s = 0.0

    def __call__(self) -> float:
        return self.t_s


def test_once_then_counted_then_a_summary_per_interval() -> None:
    clock = Clock()
    limiter = RepeatLimiter(get_logger("test"), interval_s=60.0, clock=clock)
    with structlog.testing.capture_logs() as logs:
        assert limiter.log("warning", "disk.full", error="no room") is True
        for _ in range(110 * 59):  # a minute of failures at 110 a second
            clock.t_s += 1 / 110
            limiter.log("warning", "disk.full", error="no room")
        limiter.log("error", "other.event")  # told apart by name
        clock.t_s = 61.0
        limiter.log("warning", "disk.full", error="still no room")
    full = [e for e in logs if e["event"] == "disk.full"]
    assert len(full) == 2
    assert "repeated" not in full[0] and full[0]["error"] == "no room"
    assert full[1]["repeated"] == 110 * 59 + 1 and full[1]["error"] == "still no room"
    assert [e["event"] for e in logs].count("other.event") == 1


def test_resolve_and_flush_report_what_was_counted() -> None:
    clock = Clock()
    limiter = RepeatLimiter(get_logger("test"), interval_s=60.0, clock=clock)
    with structlog.testing.capture_logs() as logs:
        for _ in range(5):
            limiter.log("warning", "a")
        limiter.resolve("a")  # over: its 4 repeats are reported, and it is forgotten
        limiter.log("warning", "a")  # a new occurrence is logged at once
        limiter.resolve("never.seen")
        for _ in range(3):
            limiter.log("error", "b", key="x")
        limiter.flush()
        limiter.flush()
    assert [(e["event"], e.get("repeated")) for e in logs] == [
        ("a", None),
        ("a", 4),
        ("a", None),
        ("b", None),
        ("b", 2),
    ]
