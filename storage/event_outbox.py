"""The driving events waiting for the fleet: an outbox that goes before the routine records.

A table `event_outbox` in the event data recorder's file (`<db>.edr.sqlite`, beside the main
database: the main store's retention never reaches it). A row leaves only when the server
accepted the event (`ack`); one the fleet's rules refuse is parked with the reason (`park`),
kept and no longer offered. The uplink's pump reads it before the heading outbox on each
round: `pending()` gives the messages oldest first (gyrogate.event_rules.event_message, seq =
the row id, which AUTOINCREMENT never reuses, so `(vehicle, seq)` stays unique across
restarts), it checks each with `check_event`, publishes them on `gyrogate/v1/<vehicle>/event`
(QoS 1) and `ack`s the ids the server acknowledged, then goes on to the heading records.

Like every SQLite statement of the daemon, its methods run on the storage thread.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from gyrogate.event_rules import event_message
from gyrogate.log import get_logger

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
        return int(cur.lastrowid)

    def pending(self, limit: int = 100) -> list[tuple[int, dict[str, Any]]]:
        """(id, wire message) of the events not yet accepted nor parked, oldest first."""
        rows = self._conn.execute(
            "SELECT id, vehicle, event, edr_id FROM event_outbox WHERE parked_reason IS NULL "
            "ORDER BY id LIMIT ?",
            (limit,),
        ).fetchall()
        return [(i, event_message(v, i, json.loads(e), edr)) for i, v, e, edr in rows]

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
