"""The two wire encodings of a record batch, told apart by their first byte, and which one
each vehicle uses.

A gateway sends either the JSON array of heading records (uplink.encoding = "json") or the
compact CBOR batch of docs/wire.md ("cbor"). A JSON batch starts with `[`, `{` or white
space; a CBOR batch of version 1 is an array of 6 items and starts with 0x86. Both ingests
(MQTT and HTTP) call `validate_payload`, so one place decides the encoding and refuses what
is neither: a CBOR batch is decoded by the shared codec (gyrogate.wire_cbor) into the same
record objects the JSON carries, which then go through the fleet's own record rules
(fleet.schema.validate_batch) exactly as JSON does. A batch the codec refuses is one reject
`bad_envelope` with the codec's reason.

`EncodingLog` keeps the encoding each vehicle was last heard with in the table
`vehicle_encodings` (one write when a vehicle's encoding changes, not per message), for the
API's vehicle info.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy import Column, String, Table, select
from sqlalchemy.exc import SQLAlchemyError

from gyrogate.fleet.db import TS, _utc, metadata
from gyrogate.fleet.partitions import create_missing_tables
from gyrogate.fleet.schema import BatchResult, Limits, Reject, json_dumps, validate_batch
from gyrogate.log import get_logger
from gyrogate.wire_cbor import WireError, decode_batch

log = get_logger(__name__)

CBOR_BATCH_START = 0x86  # CBOR major type 4 (array), 6 items
ENCODINGS = ("json", "cbor")
DEFAULT_LIMITS = Limits()

vehicle_encodings = Table(
    "vehicle_encodings",
    metadata,
    Column("vehicle", String(64), primary_key=True),
    Column("encoding", String(8), nullable=False),
    Column("since", TS, nullable=False),  # when the fleet first heard this encoding from it
)


_created: set[tuple[int, str]] = set()  # (engine, table) already created in this process


def ensure_table(db, table: Table) -> None:
    """Create a table of these modules once per database and process (checkfirst)."""
    key = (id(db.engine), table.name)
    if key not in _created:
        create_missing_tables(db.engine, table.metadata, [table])
        _created.add(key)


def encoding_of(payload: bytes | str) -> str:
    """ "cbor" or "json" (anything not CBOR is left to the JSON parser to refuse)."""
    if isinstance(payload, bytes | bytearray) and payload[:1] == bytes([CBOR_BATCH_START]):
        return "cbor"
    return "json"


def validate_payload(
    payload: bytes | str,
    expected_vehicle: str | None = None,
    limits: Limits = DEFAULT_LIMITS,
    clock: Callable[[], float] = time.time,
) -> tuple[str, BatchResult]:
    """(encoding, fleet.schema.validate_batch's result) for a batch in either encoding; never
    raises. The size limit applies to the bytes received, not to the JSON they decode to."""
    encoding = encoding_of(payload)
    if encoding == "json":
        return encoding, validate_batch(payload, expected_vehicle, limits, clock)
    if len(payload) > limits.max_payload_bytes:
        result = BatchResult()
        result.rejects.append(
            Reject("oversize", f"{len(payload)} bytes > {limits.max_payload_bytes}")
        )
        return encoding, result
    try:
        records = decode_batch(bytes(payload))
    except WireError as exc:
        result = BatchResult()
        result.rejects.append(Reject("bad_envelope", f"CBOR batch: {exc}"[:200]))
        return encoding, result
    # The codec bounds a batch to 1000 records; their JSON may be larger than the bytes
    # received, which were the ones checked against max_payload_bytes.
    as_json = json_dumps(records)
    unbounded = dataclasses.replace(limits, max_payload_bytes=max(len(as_json), 1))
    return encoding, validate_batch(as_json, expected_vehicle, unbounded, clock)


class EncodingLog:
    """The encoding each vehicle was last heard with, written through to the database only
    when it changes. `seen` only notes a change (no I/O: the MQTT worker calls it on paho's
    thread for every message, and a worker's first minute hears every vehicle for the first
    time); `flush` writes the changes noted since the last one in one statement (the
    worker's writer thread once per batch, the HTTP handler after `seen`). Thread-safe."""

    def __init__(self, db) -> None:
        self.db = db
        self._known: dict[str, str] = {}
        self._pending: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self.failures = 0

    def seen(self, vehicle: str, encoding: str, now_s: float | None = None) -> None:
        with self._lock:
            if self._known.get(vehicle) == encoding:
                return
            self._known[vehicle] = encoding
            self._pending[vehicle] = {
                "vehicle": vehicle,
                "encoding": encoding,
                "since": _utc(now_s or time.time()),
            }

    def flush(self) -> None:
        """Write what `seen` noted; on a database error it stays noted for the next flush
        (informational only: the batches it came with are stored all the same)."""
        with self._lock:
            rows, self._pending = list(self._pending.values()), {}
        if not rows:
            return
        try:
            ensure_table(self.db, vehicle_encodings)
            stmt = self.db._insert(vehicle_encodings)
            stmt = stmt.on_conflict_do_update(
                index_elements=["vehicle"],
                set_={"encoding": stmt.excluded.encoding, "since": stmt.excluded.since},
            )
            with self.db.engine.begin() as conn:
                conn.execute(stmt, rows)
        except SQLAlchemyError as exc:
            with self._lock:
                for row in rows:  # a newer change noted meanwhile wins
                    self._pending.setdefault(row["vehicle"], row)
            if self.failures == 0:
                log.warning("encoding.not_recorded", vehicles=len(rows), error=str(exc)[:200])
            self.failures += 1


def with_encodings(db, vehicles: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The API's vehicle list with each vehicle's `encoding` ("json", "cbor"; None: no batch
    heard yet) and since when."""
    ensure_table(db, vehicle_encodings)
    with db.engine.connect() as conn:
        rows = {r.vehicle: r for r in conn.execute(select(vehicle_encodings))}
    for v in vehicles:
        row = rows.get(v["vehicle"])
        v["encoding"] = None if row is None else row.encoding
        v["encoding_since"] = None if row is None else _aware_iso(row.since)
    return vehicles


def _aware_iso(t) -> str:
    from gyrogate.fleet.db import _aware, _iso

    return _iso(_aware(t))
