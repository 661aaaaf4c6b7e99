"""The driving events the cars send: validated on receipt, stored once per (vehicle, seq).

A car sends its events (harsh braking, acceleration, cornering, impacts) as a JSON array of
version-1 event messages on `<prefix>/<vehicle>/event` (gyrogate.event_rules). Each one is
checked with `check_event` against the topic's vehicle; one that fails is a Reject with the
rule's reason, counted like a refused heading record. The table `vehicle_event` has its own
MetaData, created by `EventStore` beside the fleet's tables; a message seen twice (a
redelivery after a lost PUBACK) is stored once.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import Query
from fastapi.responses import JSONResponse
from sqlalchemy import (
    Boolean,
    Column,
    Float,
    Index,
    Integer,
    MetaData,
    String,
    Table,
    UniqueConstraint,
    select,
)
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Engine
from starlette.concurrency import run_in_threadpool

from gyrogate.event_rules import check_event
from gyrogate.fleet.db import create_tables
from gyrogate.fleet.schema import Reject
from gyrogate.record_rules import RecordInvalid

events_metadata = MetaData()

vehicle_event = Table(
    "vehicle_event",
    events_metadata,
    Column("id", Integer, primary_key=True, autoincrement=True),
    Column("vehicle", String(64), nullable=False),
    Column("seq", Integer, nullable=False),
    Column("kind", String(16), nullable=False),
    Column("t_unix_s", Float, nullable=False),
    Column("duration_s", Float),
    Column("peak_g", Float),
    Column("delta_v_mps", Float),
    Column("speed_before_mps", Float),
    Column("speed_after_mps", Float),
    Column("heading_deg", Float),
    Column("lat_deg", Float),
    Column("lon_deg", Float),
    Column("saturated", Boolean, nullable=False),
    Column("gps_checked", Boolean, nullable=False),
    Column("edr_id", Integer),
    UniqueConstraint("vehicle", "seq", name="vehicle_event_vehicle_seq"),
    Index("vehicle_event_vehicle_t", "vehicle", "t_unix_s"),
)

_ROW_KEYS = {"t": "t_unix_s", "lat": "lat_deg", "lon": "lon_deg"}
MAX_EVENTS_PER_MESSAGE = 1000


def parse_events(payload: bytes, vehicle: str) -> tuple[list[dict[str, Any]], list[Reject]]:
    """The rows of one event message (a JSON array) published under `vehicle`'s topic."""
    try:
        items = json.loads(payload)
    except (UnicodeDecodeError, ValueError) as exc:
        return [], [Reject("bad_envelope", f"event payload is not JSON: {exc}")]
    if not isinstance(items, list) or len(items) > MAX_EVENTS_PER_MESSAGE:
        return [], [Reject("bad_envelope", "event payload must be an array of events")]
    rows: list[dict[str, Any]] = []
    rejects: list[Reject] = []
    for item in items:
        try:
            row = check_event(item, expected_vehicle=vehicle)
        except RecordInvalid as exc:
            rejects.append(Reject(exc.reason, f"event: {exc}"))
            continue
        rows.append({_ROW_KEYS.get(k, k): v for k, v in row.items()})
    return rows, rejects


class EventStore:
    """The `vehicle_event` table on the fleet's engine (created when missing)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        create_tables(events_metadata, engine)

    def store(self, rows: list[dict[str, Any]]) -> int:
        """Insert the rows, a (vehicle, seq) already stored left as it is; how many were new."""
        if not rows:
            return 0
        dialect = postgresql if self.engine.dialect.name == "postgresql" else sqlite
        stmt = dialect.insert(vehicle_event).on_conflict_do_nothing(
            index_elements=["vehicle", "seq"]
        )
        with self.engine.begin() as conn:
            return max(0, int(conn.execute(stmt, rows).rowcount or 0))

    def events(self, vehicle: str, limit: int = 100) -> list[dict[str, Any]]:
        """The vehicle's newest events first."""
        q = (
            select(vehicle_event)
            .where(vehicle_event.c.vehicle == vehicle)
            .order_by(vehicle_event.c.t_unix_s.desc())
            .limit(limit)
        )
        with self.engine.connect() as conn:
            return [{k: v for k, v in r._mapping.items() if k != "id"} for r in conn.execute(q)]


def add_event_routes(app: Any, store: EventStore, reader: list[Any], check_vehicle: Any) -> None:
    """`GET /api/v1/vehicles/{vehicle}/events`: the vehicle's newest events first, for the
    operators who may read the API (the `reader` dependencies, as the other endpoints)."""

    @app.get(
        "/api/v1/vehicles/{vehicle}/events",
        dependencies=reader,
        summary="A vehicle's driving events, newest first",
    )
    async def get_events(
        vehicle: str,
        limit: int = Query(100, ge=1, le=10_000, description="most events returned"),
    ) -> JSONResponse:
        check_vehicle(vehicle)
        return JSONResponse(await run_in_threadpool(store.events, vehicle, limit))
