"""Counting rejected records by reason and vehicle, with logging that cannot flood.

A misbehaving gateway may send thousands of bad records a second: each (reason, vehicle)
pair is logged at most once per `log_interval_s`, with how many were suppressed since.
Counts accumulate in memory and are drained into the database's rejects table by the MQTT
worker and the HTTP server alike (`flush_to`).

Rejects of an invalid or unregistered vehicle id are counted under the vehicle "?" (the id
is in the logged detail): made-up ids must not grow the table or this counter without bound.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable

from sqlalchemy.exc import SQLAlchemyError

from gyrogate.fleet.schema import Reject
from gyrogate.log import get_logger
from gyrogate.vehicle_id import is_vehicle_id

log = get_logger("gyrogate.fleet.rejects")


class RejectCounter:
    """Thread-safe counts of rejects per (reason, vehicle).

    log_interval_s: minimum time between two log lines for one (reason, vehicle), default 60 s.
    """

    def __init__(self, log_interval_s: float = 60.0, clock: Callable[[], float] = time.monotonic):
        self.log_interval_s = log_interval_s
        self._clock = clock
        self._lock = threading.Lock()
        self.totals: Counter[str] = Counter()  # by reason, since start
        self._pending: Counter[tuple[str, str]] = Counter()  # not yet in the database
        self._last_log: dict[tuple[str, str], float] = {}
        self._suppressed: Counter[tuple[str, str]] = Counter()
        self.log_lines = 0

    def add(self, rejects: Iterable[Reject], vehicle: str, source: str) -> None:
        """Count and (rate-limited) log; `vehicle` is who sent it (topic or token), may be '?'."""
        now = self._clock()
        to_log = []
        with self._lock:
            for r in rejects:
                who = vehicle if is_vehicle_id(vehicle) and r.reason != "unknown_vehicle" else "?"
                key = (r.reason, who)
                self.totals[r.reason] += 1
                self._pending[key] += 1
                last = self._last_log.get(key)
                if last is None or now - last >= self.log_interval_s:
                    self._last_log[key] = now
                    to_log.append((r, self._suppressed.pop(key, 0)))
                else:
                    self._suppressed[key] += 1
            self.log_lines += len(to_log)
        for r, suppressed in to_log:
            log.warning(
                "record rejected",
                reason=r.reason,
                detail=r.detail,
                vehicle=vehicle[:80],
                index=r.index,
                source=source,
                suppressed_since_last=suppressed,
            )

    def drain(self) -> dict[tuple[str, str], int]:
        """Counts since the last drain (for the database), reset to zero."""
        with self._lock:
            out = dict(self._pending)
            self._pending.clear()
        return out

    def restore(self, counts: dict[tuple[str, str], int]) -> None:
        """Put drained counts back after a failed database write."""
        with self._lock:
            self._pending.update(counts)

    def flush_to(self, db) -> None:
        """Add the counts since the last flush to `db`'s rejects table (FleetDB); on a
        database error they are kept for the next flush."""
        counts = self.drain()
        if not counts:
            return
        try:
            db.add_reject_counts(counts)
        except (SQLAlchemyError, OSError) as exc:
            self.restore(counts)
            log.error("could not store reject counts", error=repr(exc)[:300])
