"""Heading records and the uplink's outbox: what the gateway promised to deliver.

A record is stored and enqueued in one transaction, with the next seq of its vehicle (seqs
continue after a restart, after retention and after a recovery). It leaves the outbox only by
outbox_ack, once the server accepted it; a record the server refuses for good is parked
(kept, unsent, counted by reason) until outbox_unpark. Retention never evicts an outbox row.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import replace

from sqlalchemy import (
    ColumnElement,
    Connection,
    Engine,
    and_,
    delete,
    func,
    insert,
    select,
    tuple_,
    update,
)

from gyrogate.log import get_logger
from gyrogate.records import HeadingRecord
from gyrogate.storage.models import OutboxEntry
from gyrogate.storage.rows import heading_row, record_from_row
from gyrogate.storage.schema import headings
from gyrogate.storage.schema import outbox as outbox_t
from gyrogate.storage.transactions import HEADINGS_EVICTED, HEADINGS_FLOOR, Transactions

log = get_logger("gyrogate.storage")

RecordKey = tuple[str, int]
AnyKey = RecordKey | HeadingRecord | OutboxEntry


def _keys(keys: Iterable[AnyKey]) -> list[RecordKey]:
    out = []
    for k in keys:
        if isinstance(k, HeadingRecord | OutboxEntry):
            k = k.key
        out.append((str(k[0]), int(k[1])))
    return out


def _where(keys: list[RecordKey]) -> ColumnElement[bool]:
    return tuple_(outbox_t.c.vehicle, outbox_t.c.seq).in_(keys)


class Outbox(Transactions):
    def __init__(self, engine: Engine, *, full_retries: int, read_only: bool) -> None:
        super().__init__(engine, full_retries=full_retries, read_only=read_only)
        self._heading_next: dict[str, int] = {}

    def next_heading_seq(self, vehicle: str) -> int:
        """The seq the next heading record of `vehicle` will get."""
        with self._lock:
            if vehicle not in self._heading_next:

                def q(conn: Connection) -> int:
                    top = conn.execute(
                        select(func.max(headings.c.seq)).where(headings.c.vehicle == vehicle)
                    ).scalar()
                    evicted = self._counter(conn, HEADINGS_EVICTED + vehicle)
                    floor = self._counter(conn, HEADINGS_FLOOR)
                    return max(top or 0, evicted or 0, floor or 0) + 1

                self._heading_next[vehicle] = self._read(q)
            return self._heading_next[vehicle]

    def add_heading_record(self, record: HeadingRecord) -> HeadingRecord:
        """Assign the next seq of record.vehicle, store the record and enqueue it in the
        outbox, in one transaction. Returns the record with its seq."""
        with self._lock:
            seq = self.next_heading_seq(record.vehicle)
            row = heading_row(record, seq)
            queued = {
                "vehicle": record.vehicle,
                "seq": seq,
                "enqueued_s": time.time(),
                "attempts": 0,
                "parked": False,
            }

            def fn(conn: Connection) -> None:
                conn.execute(insert(headings), row)
                conn.execute(insert(outbox_t), queued)

            self._write(fn, "heading")
            self._heading_next[record.vehicle] = seq + 1
        return replace(record, seq=seq)

    def heading_records(
        self, vehicle: str | None = None, start_seq: int | None = None, limit: int | None = None
    ) -> list[HeadingRecord]:
        """Stored heading records (sent or not), by vehicle and seq."""
        q = select(headings)
        if vehicle is not None:
            q = q.where(headings.c.vehicle == vehicle)
        if start_seq is not None:
            q = q.where(headings.c.seq >= start_seq)
        q = q.order_by(headings.c.vehicle, headings.c.seq).limit(limit)
        return [record_from_row(r) for r in self._read(lambda c: c.execute(q).all())]

    def outbox_peek(self, limit: int = 100, *, include_parked: bool = False) -> list[OutboxEntry]:
        """The oldest `limit` records waiting for the uplink (by vehicle, seq); nothing is
        removed: delete them with outbox_ack once the server acknowledged them."""
        j = outbox_t.join(
            headings,
            and_(outbox_t.c.vehicle == headings.c.vehicle, outbox_t.c.seq == headings.c.seq),
        )
        q = select(
            headings,
            outbox_t.c.enqueued_s,
            outbox_t.c.attempts,
            outbox_t.c.parked,
            outbox_t.c.last_attempt_s,
            outbox_t.c.last_error,
        ).select_from(j)
        if not include_parked:
            q = q.where(outbox_t.c.parked.is_(False))
        q = q.order_by(outbox_t.c.vehicle, outbox_t.c.seq).limit(limit)
        return [
            OutboxEntry(
                record_from_row(r),
                float(r.enqueued_s),
                int(r.attempts),
                bool(r.parked),
                r.last_attempt_s,
                r.last_error,
            )
            for r in self._read(lambda c: c.execute(q).all())
        ]

    def outbox_ack(self, keys: Iterable[AnyKey]) -> int:
        """Delete acknowledged records from the outbox; returns how many were there."""
        ks = _keys(keys)
        if not ks:
            return 0
        with self._lock:
            return self._write(
                lambda c: c.execute(delete(outbox_t).where(_where(ks))).rowcount,
                "ack",
                evict_on_full=False,
            )

    def outbox_attempted(self, keys: Iterable[AnyKey], error: str | None = None) -> int:
        """Count one delivery attempt (and its error, if any) for these records."""
        ks = _keys(keys)
        if not ks:
            return 0
        stmt = (
            update(outbox_t)
            .where(_where(ks))
            .values(attempts=outbox_t.c.attempts + 1, last_attempt_s=time.time(), last_error=error)
        )
        with self._lock:
            return self._write(lambda c: c.execute(stmt).rowcount, "attempt")

    def outbox_park(self, keys: Iterable[AnyKey], reason: str) -> int:
        """Set records aside that the server refuses for good: kept, unsent, not peeked."""
        ks = _keys(keys)
        if not ks:
            return 0
        stmt = update(outbox_t).where(_where(ks)).values(parked=True, last_error=reason)
        with self._lock:
            n = self._write(lambda c: c.execute(stmt).rowcount, "park")
        # the uplink logs refusals itself, rate-limited: a bad stream would flood this line
        log.debug("storage.outbox_parked", count=n, reason=reason)
        return n

    def outbox_parked(self, top: int = 5) -> tuple[int, list[tuple[str, int]]]:
        """How many records are parked, and the `top` commonest reasons with their counts."""
        q = (
            select(outbox_t.c.last_error, func.count())
            .where(outbox_t.c.parked.is_(True))
            .group_by(outbox_t.c.last_error)
            .order_by(func.count().desc(), outbox_t.c.last_error)
        )
        rows = self._read(lambda c: c.execute(q).all())
        total = sum(int(n) for _, n in rows)
        return total, [(str(reason or ""), int(n)) for reason, n in rows[:top]]

    def outbox_unpark(self) -> int:
        """Put every parked record back in line (e.g. after a server fix)."""
        stmt = update(outbox_t).where(outbox_t.c.parked.is_(True)).values(parked=False)
        with self._lock:
            return self._write(lambda c: c.execute(stmt).rowcount, "unpark")

    def outbox_count(self, *, include_parked: bool = True) -> int:
        q = select(func.count()).select_from(outbox_t)
        if not include_parked:
            q = q.where(outbox_t.c.parked.is_(False))
        return int(self._read(lambda c: c.execute(q).scalar_one()))
