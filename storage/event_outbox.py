"""The driving events waiting for the fleet: an outbox that goes before the routine records.

A table `event_outbox` in the event data recorder's file (`<db>.edr.sqlite`, beside the main
database: the main store's retention never reaches it). A row leaves only when the server
accepted the event (`ack`); one the fleet's rules refuse is parked with the reason (`park`),
kept and no longer offered. The uplink's pump reads it before the heading outbox on each
round: `next_batch()` gives the next messages oldest first as one JSON array, each checked
with `check_event` (one the rules refuse is parked with the reason, not sent), the pump
publishes it on `gyrogate/v1/<vehicle>/event` (QoS 1) and `ack`s the ids once the server
acknowledged it (a failure leaves them for the next round), then goes on to the heading
records. `pending()` is the same queue unchecked. The messages: gyrogate.event_rules
.event_message, seq = the row id, which AUTOINCREMENT never reuses, so `(vehicle, seq)`
stays unique across restarts.

Like every SQLite statement of the daemon, its methods run on the storage thread.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from gyrogate.event_rules import check_event, event_message
from gyrogate.log import get_logger
from gyrogate.record_rules import RecordInvalid

log = get_logger("gyrogate.events")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS event_outbox (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    vehicle TEXT NOT NULL,
    event TEXT NOT NULL,
    edr_id INTEGER,
    created_unix_s REAL NOT NULL,
    parked_reason TEXT
);
"""


class EventOutbox:
    def __init__(self, conn: sqlite3.Connection) -> None:
        self._conn = conn

    @classmethod
    def open(cls, path: str | Path) -> EventOutbox:
        conn = sqlite3.connect(Path(path), check_same_thread=False, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        conn.executescript(_SCHEMA)
        return cls(conn)

    def close(self) -> None:
        self._conn.close()

    def add(self, vehicle: str, event: Mapping[str, Any], edr_id: int | None = None) -> int:
        """Queue one event (DrivingEvent.to_dict()); its seq (the row id)."""
        cur = self._conn.execute(
            "INSERT INTO event_outbox (vehicle, event, edr_id, created_unix_s) VALUES (?,?,?,?)",
            (vehicle, json.dumps(dict(event)), edr_id, time.time()),
        )
        assert cur.lastrowid is not None
        return cur.lastrowid

    def pending(self, limit: int = 100) -> list[tuple[int, dict[str, Any]]]:
        """(id, wire message) of the events not yet accepted nor parked, oldest first."""
        rows = self._conn.execute(
            "SELECT id, vehicle, event, edr_id FROM event_outbox WHERE parked_reason IS NULL "
            "ORDER BY id LIMIT ?",
            (limit,),
        ).fetchall()
        return [(i, event_message(v, i, json.loads(e), edr)) for i, v, e, edr in rows]

    def next_batch(
        self, expected_vehicle: str | None = None, max_bytes: int = 16384, limit: int = 100
    ) -> tuple[list[int], bytes]:
        """The next events to send, checked: (ids, a JSON array of their messages) within
        max_bytes (at least one event when any is pending). A message the fleet's rules
        refuse is parked here with the reason, so it never holds up the ones behind it."""
        ids: list[int] = []
        parts: list[bytes] = []
        size = 2
        for event_id, msg in self.pending(limit):
            try:
                check_event(msg, expected_vehicle=expected_vehicle)
            except RecordInvalid as exc:
                self.park(event_id, str(exc))
                continue
            enc = json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
            if parts and size + len(enc) + 1 > max_bytes:
                break
            ids.append(event_id)
            parts.append(enc)
            size += len(enc) + 1
        return ids, b"[" + b",".join(parts) + b"]"

    def ack(self, ids: Iterable[int]) -> int:
        """The server accepted these: they leave the outbox. How many did."""
        ids = list(ids)
        if not ids:
            return 0
        marks = ",".join("?" * len(ids))
        cur = self._conn.execute(f"DELETE FROM event_outbox WHERE id IN ({marks})", ids)
        return cur.rowcount

    def park(self, event_id: int, reason: str) -> None:
        """Refused for good (the rules, or the fleet): kept with the reason, not offered."""
        self._conn.execute(
            "UPDATE event_outbox SET parked_reason=? WHERE id=?", (reason[:200], event_id)
        )
        log.warning("events.parked", seq=event_id, reason=reason)

    def count(self, *, include_parked: bool = True) -> int:
        where = "" if include_parked else " WHERE parked_reason IS NULL"
        return int(self._conn.execute(f"SELECT COUNT(*) FROM event_outbox{where}").fetchone()[0])
