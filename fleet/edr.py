"""The event data recorder's windows the cars send: summary and raw chunks, stored once.

A car sends a crash window on `<prefix>/<vehicle>/edr` (gyrogate.edr_wire, CBOR): its
summary, then its raw blocks in chunks. The ingest worker checks each message with
`edr_wire.parse_message` against the topic's vehicle (a bad one is a Reject with its reason,
counted like a refused record, and never holds up the ones behind it) and stores it here, in
tables of their own MetaData created by `EdrFleetStore` beside the fleet's:

- `fleet_edr_window`: one row per (vehicle, edr_id): the summary, the chunk count, when the
  window became complete, when the acknowledgement went to the car and when the car
  answered it;
- `fleet_edr_chunk`: one row per (vehicle, edr_id, chunk) stored;
- `fleet_edr_block`: the raw blocks, bytes as the car stored them, one row per (vehicle,
  edr_id, n);
- `fleet_edr_gap`: the blocks the car found corrupt in its file and sent as gaps (index and
  reason, no words), one row per (vehicle, edr_id, n): a window with gaps completes like any
  other (its chunks are all there) and lists them as `blocks_missing`.

Every insert ignores a row already there, so a redelivered message is stored once. A window
is complete when its summary and every chunk below its count are stored; the worker then
publishes the `edr_ack` command on `<prefix>/<vehicle>/cmd/edr-ack/<edr_id>` (retained, QoS
1, with a message expiry: uplink/commands.py on the car validates it and frees the window),
again for any later message of a complete window (the car missed the first, or restarted).
The car's answer on `<prefix>/<vehicle>/ack` is recorded (`car_acked_unix_s`) and the
retained command cleared. A car on HTTP POSTs the same messages to `/api/v1/edr`
(fleet/http_ingest.py: the same `parse_edr` against the token's vehicle and the same
`store`); there the edr_ack goes into the command store (`command_store.record_edr_ack`)
for the answers' `commands`, and its answer on `/api/v1/command-acks` is recorded here too
(`edr_ack_answered`, `car_acked`). `GET /api/v1/vehicles/{id}/edr` lists a vehicle's windows with
their summaries' figures, `GET /api/v1/vehicles/{id}/edr/{edr_id}` gives one with its
delta-v series and whether it is complete. `retention` deletes the windows triggered
before a cutoff (`[fleet] edr_retention_days`) with their chunks, blocks and gaps, and the
parts of windows whose summary never came that were received before it.
"""

from __future__ import annotations

import json
import time
from typing import Any

from fastapi import HTTPException, Query, Request
from fastapi import Path as FastPath
from fastapi.responses import JSONResponse
from sqlalchemy import (
    BigInteger,
    Column,
    Float,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Table,
    Text,
    UniqueConstraint,
    delete,
    func,
    select,
    update,
)
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Connection, Engine
from starlette.concurrency import run_in_threadpool

from gyrogate.edr_wire import ID_MAX, EdrWireError, parse_message
from gyrogate.fleet.partitions import create_missing_tables
from gyrogate.fleet.schema import Reject

edr_metadata = MetaData()

fleet_edr_window = Table(
    "fleet_edr_window",
    edr_metadata,
    Column("id", Integer, primary_key=True, autoincrement=True),
    Column("vehicle", String(64), nullable=False),
    Column("edr_id", BigInteger, nullable=False),
    Column("chunks", Integer, nullable=False),
    Column("blocks", Integer, nullable=False),
    Column("summary", Text, nullable=False),
    Column("trigger_t_unix_s", Float),
    Column("max_delta_v_mps", Float),
    Column("received_unix_s", Float, nullable=False),
    Column("complete_unix_s", Float),
    Column("ack_sent_unix_s", Float),
    Column("car_acked_unix_s", Float),
    UniqueConstraint("vehicle", "edr_id", name="fleet_edr_window_vehicle_edr"),
)

fleet_edr_chunk = Table(
    "fleet_edr_chunk",
    edr_metadata,
    Column("vehicle", String(64), primary_key=True),
    Column("edr_id", BigInteger, primary_key=True),
    Column("chunk", Integer, primary_key=True),
    Column("chunks", Integer, nullable=False),
    Column("gyro_range_dps", Integer, nullable=False),
    Column("mounting", String(32), nullable=False),
    Column("received_unix_s", Float, nullable=False),
)

fleet_edr_block = Table(
    "fleet_edr_block",
    edr_metadata,
    Column("vehicle", String(64), primary_key=True),
    Column("edr_id", BigInteger, primary_key=True),
    Column("n", Integer, primary_key=True),
    Column("phase", String(4), nullable=False),
    Column("n_frames", Integer, nullable=False),
    Column("crc32", BigInteger, nullable=False),
    Column("words", LargeBinary, nullable=False),
    Column("t_s", LargeBinary, nullable=False),
)

fleet_edr_gap = Table(
    "fleet_edr_gap",
    edr_metadata,
    Column("vehicle", String(64), primary_key=True),
    Column("edr_id", BigInteger, primary_key=True),
    Column("n", Integer, primary_key=True),
    Column("reason", String(16), nullable=False),
)

# child tables of a window, deleted with it (no foreign keys: chunks may come before it)
_PARTS = (("chunks", fleet_edr_chunk), ("blocks", fleet_edr_block), ("gaps", fleet_edr_gap))

ACK_TOPIC_KIND = "edr-ack"
ACK_ID_PREFIX = "edr-"  # the command id: edr-<edr_id>, so that the car's answer names it
# The broker drops a retained edr_ack nobody fetched after this long, and the HTTP answers
# stop carrying it (a car off the road for a month sends its window's chunks again on
# return, and gets the command anew).
EDR_ACK_EXPIRY_S = 30 * 86400


def parse_edr(payload: bytes, vehicle: str) -> tuple[list[dict[str, Any]], list[Reject]]:
    """One message published under `vehicle`'s edr topic: ([message], []) or ([], [why])."""
    try:
        return [parse_message(payload, vehicle)], []
    except EdrWireError as exc:
        return [], [Reject(f"edr_{exc.reason}", f"edr: {exc}"[:300])]


def edr_ack_answered(payload: bytes, vehicle: str) -> list[tuple[str, int]]:
    """[(vehicle, edr_id)] when the car's answer (its MQTT ack topic or `POST
    /api/v1/command-acks`) accepts an edr_ack; [] for any other answer (fleet/commands.py
    records those of live tracking)."""
    try:
        ack = json.loads(payload)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return []
    if (
        not isinstance(ack, dict)
        or ack.get("vehicle") != vehicle
        or ack.get("accepted") is not True
    ):
        return []
    edr_id = edr_id_of_ack(ack.get("id"))
    return [] if edr_id is None else [(vehicle, edr_id)]


def ack_topic(prefix: str, vehicle: str, edr_id: int) -> str:
    return f"{prefix.rstrip('/')}/{vehicle}/cmd/{ACK_TOPIC_KIND}/{edr_id}"


def ack_command(vehicle: str, edr_id: int) -> dict[str, Any]:
    """The edr_ack command (uplink/commands.py on the car)."""
    return {
        "v": 1,
        "id": f"{ACK_ID_PREFIX}{edr_id}",
        "vehicle": vehicle,
        "kind": "edr_ack",
        "edr_id": edr_id,
    }


def edr_id_of_ack(ack_id: Any) -> int | None:
    """The window an acknowledgement's id names (edr-<n>), None for another command."""
    if not isinstance(ack_id, str) or not ack_id.startswith(ACK_ID_PREFIX):
        return None
    digits = ack_id[len(ACK_ID_PREFIX) :]
    return int(digits) if digits.isdigit() and len(digits) <= 19 else None


class EdrFleetStore:
    """The three tables on the fleet's engine (created when missing)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        create_missing_tables(engine, edr_metadata)
        self._dialect = postgresql if engine.dialect.name == "postgresql" else sqlite

    def _insert_new(
        self, conn: Connection, table: Table, keys: list[str], rows: list[dict[str, Any]]
    ) -> None:
        """Insert the rows, one whose `keys` are there already left as it is."""
        if rows:
            stmt = self._dialect.insert(table).on_conflict_do_nothing(index_elements=keys)
            conn.execute(stmt, rows)

    def store(self, messages: list[dict[str, Any]]) -> list[tuple[str, int]]:
        """Store checked messages (parse_message's) in one transaction; the windows they
        touched that are complete now, (vehicle, edr_id), to acknowledge to the car."""
        if not messages:
            return []
        now = time.time()
        windows, chunks, blocks, gaps = [], [], [], []
        for m in messages:
            key = {"vehicle": m["vehicle"], "edr_id": m["edr_id"]}
            if m["type"] == "edr_summary":
                s = m["summary"]
                trig = s.get("trigger") if isinstance(s.get("trigger"), dict) else {}
                mdv = s.get("max_delta_v") if isinstance(s.get("max_delta_v"), dict) else {}
                windows.append(
                    {
                        **key,
                        "chunks": m["chunks"],
                        "blocks": m["blocks"],
                        "summary": json.dumps(s, allow_nan=False, default=str),
                        "trigger_t_unix_s": _float(trig.get("t_unix_s")),
                        "max_delta_v_mps": _float(mdv.get("resultant_mps")),
                        "received_unix_s": now,
                    }
                )
                continue
            chunks.append(
                {
                    **key,
                    "chunk": m["chunk"],
                    "chunks": m["chunks"],
                    "gyro_range_dps": m["gyro_range_dps"],
                    "mounting": ",".join(m["mounting"]),
                    "received_unix_s": now,
                }
            )
            for n, phase, n_frames, crc, words, t_s in m["blocks"]:
                blocks.append(
                    {
                        **key,
                        "n": n,
                        "phase": phase,
                        "n_frames": n_frames,
                        "crc32": crc,
                        "words": words,
                        "t_s": t_s,
                    }
                )
            gaps.extend({**key, "n": n, "reason": reason} for n, reason in m["gaps"])
        touched = sorted({(m["vehicle"], m["edr_id"]) for m in messages})
        with self.engine.begin() as conn:
            self._insert_new(conn, fleet_edr_window, ["vehicle", "edr_id"], windows)
            self._insert_new(conn, fleet_edr_chunk, ["vehicle", "edr_id", "chunk"], chunks)
            self._insert_new(conn, fleet_edr_block, ["vehicle", "edr_id", "n"], blocks)
            self._insert_new(conn, fleet_edr_gap, ["vehicle", "edr_id", "n"], gaps)
            complete = [k for k in touched if self._complete(conn, *k, now)]
        return complete

    def _complete(self, conn: Connection, vehicle: str, edr_id: int, now: float) -> bool:
        w = fleet_edr_window.c
        row = conn.execute(
            select(w.chunks, w.complete_unix_s).where(w.vehicle == vehicle, w.edr_id == edr_id)
        ).first()
        if row is None:
            return False  # the summary is not here yet
        if row.complete_unix_s is not None:
            return True
        c = fleet_edr_chunk.c
        (have,) = conn.execute(
            select(func.count()).where(
                c.vehicle == vehicle, c.edr_id == edr_id, c.chunk < row.chunks
            )
        ).one()
        if have < row.chunks:
            return False
        conn.execute(
            update(fleet_edr_window)
            .where(w.vehicle == vehicle, w.edr_id == edr_id)
            .values(complete_unix_s=now)
        )
        return True

    def ack_sent(self, vehicle: str, edr_id: int) -> None:
        w = fleet_edr_window.c
        with self.engine.begin() as conn:
            conn.execute(
                update(fleet_edr_window)
                .where(w.vehicle == vehicle, w.edr_id == edr_id)
                .values(ack_sent_unix_s=time.time())
            )

    def car_acked(self, vehicle: str, edr_id: int) -> bool:
        """The car acknowledged the window's edr_ack; False when no such window."""
        w = fleet_edr_window.c
        with self.engine.begin() as conn:
            done = conn.execute(
                update(fleet_edr_window)
                .where(w.vehicle == vehicle, w.edr_id == edr_id)
                .values(car_acked_unix_s=time.time())
            ).rowcount
        return bool(done)

    def retention(self, max_age_s: float, *, now_s: float | None = None) -> dict[str, int]:
        """Delete the windows triggered more than max_age_s ago (complete or not; one whose
        summary gave no trigger time by when it was received) with their chunks, blocks and
        gaps, and the parts of a window whose summary never came received before then.
        Returns the rows deleted per table: windows, chunks, blocks, gaps."""
        cutoff = (time.time() if now_s is None else now_s) - max_age_s
        w, c = fleet_edr_window.c, fleet_edr_chunk.c
        counts = {"windows": 0, **{name: 0 for name, _ in _PARTS}}
        with self.engine.begin() as conn:
            old = conn.execute(
                select(w.vehicle, w.edr_id).where(
                    func.coalesce(w.trigger_t_unix_s, w.received_unix_s) < cutoff
                )
            ).all()
            has_window = select(w.id).where(w.vehicle == c.vehicle, w.edr_id == c.edr_id).exists()
            orphans = conn.execute(
                select(c.vehicle, c.edr_id)
                .where(c.received_unix_s < cutoff, ~has_window)
                .distinct()
            ).all()
            for vehicle, edr_id in {(r[0], r[1]) for r in [*old, *orphans]}:
                for name, table in _PARTS:
                    t = table.c
                    counts[name] += conn.execute(
                        delete(table).where(t.vehicle == vehicle, t.edr_id == edr_id)
                    ).rowcount
                counts["windows"] += conn.execute(
                    delete(fleet_edr_window).where(w.vehicle == vehicle, w.edr_id == edr_id)
                ).rowcount
        return counts

    # -- reading -------------------------------------------------------------------------

    def windows(self, vehicle: str, limit: int = 100) -> list[dict[str, Any]]:
        """The vehicle's windows, newest trigger first, with their summaries' figures (the
        series left out) and the chunks stored."""
        w, c = fleet_edr_window.c, fleet_edr_chunk.c
        have = (
            select(func.count())
            .where(c.vehicle == w.vehicle, c.edr_id == w.edr_id, c.chunk < w.chunks)
            .scalar_subquery()
        )
        q = (
            select(fleet_edr_window, have.label("chunks_stored"))
            .where(w.vehicle == vehicle)
            .order_by(w.trigger_t_unix_s.desc(), w.edr_id.desc())
            .limit(limit)
        )
        with self.engine.connect() as conn:
            rows = [dict(r._mapping) for r in conn.execute(q)]
            g = fleet_edr_gap.c
            missing: dict[int, list[int]] = {}
            gap_rows = conn.execute(
                select(g.edr_id, g.n)
                .where(g.vehicle == vehicle, g.edr_id.in_([r["edr_id"] for r in rows]))
                .order_by(g.edr_id, g.n)
            )
            for edr_id, n in gap_rows:
                missing.setdefault(edr_id, []).append(n)
        out = []
        for r in rows:
            r["blocks_missing"] = missing.get(r["edr_id"], [])
            item = _window_row(r)
            summary = item.pop("summary")
            summary.pop("delta_v", None)
            item["summary"] = summary
            out.append(item)
        return out

    def window(self, vehicle: str, edr_id: int) -> dict[str, Any] | None:
        """One window: its summary (delta-v series included), chunks stored, complete."""
        w, c = fleet_edr_window.c, fleet_edr_chunk.c
        with self.engine.connect() as conn:
            row = conn.execute(
                select(fleet_edr_window).where(w.vehicle == vehicle, w.edr_id == edr_id)
            ).first()
            if row is None:
                return None
            r = dict(row._mapping)
            (r["chunks_stored"],) = conn.execute(
                select(func.count()).where(
                    c.vehicle == vehicle, c.edr_id == edr_id, c.chunk < r["chunks"]
                )
            ).one()
            g = fleet_edr_gap.c
            r["blocks_missing"] = list(
                conn.execute(
                    select(g.n).where(g.vehicle == vehicle, g.edr_id == edr_id).order_by(g.n)
                ).scalars()
            )
        return _window_row(r)

    def blocks(self, vehicle: str, edr_id: int) -> list[tuple[int, str, int, int, bytes, bytes]]:
        """The raw blocks stored of a window in order, (n, phase, n_frames, crc32, words,
        t_s): the bytes as the car stored them (a gap's index is in `blocks_missing`)."""
        b = fleet_edr_block.c
        q = (
            select(b.n, b.phase, b.n_frames, b.crc32, b.words, b.t_s)
            .where(b.vehicle == vehicle, b.edr_id == edr_id)
            .order_by(b.n)
        )
        with self.engine.connect() as conn:
            return [
                (r.n, r.phase, r.n_frames, int(r.crc32), bytes(r.words), bytes(r.t_s))
                for r in conn.execute(q)
            ]


def _float(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else None


def _window_row(r: dict[str, Any]) -> dict[str, Any]:
    return {
        "edr_id": r["edr_id"],
        "trigger_t_unix_s": r["trigger_t_unix_s"],
        "max_delta_v_mps": r["max_delta_v_mps"],
        "chunks": r["chunks"],
        "chunks_stored": r["chunks_stored"],
        "blocks": r["blocks"],
        "blocks_missing": r["blocks_missing"],
        "complete": r["complete_unix_s"] is not None,
        "complete_unix_s": r["complete_unix_s"],
        "ack_sent_unix_s": r["ack_sent_unix_s"],
        "car_acked_unix_s": r["car_acked_unix_s"],
        "received_unix_s": r["received_unix_s"],
        "summary": json.loads(r["summary"]),
    }


def add_edr_routes(app: Any, store: EdrFleetStore, reader: list[Any], check_visible: Any) -> None:
    """`GET /api/v1/vehicles/{vehicle}/edr` and `.../edr/{edr_id}`, for the operators who
    may read the API (the `reader` dependencies, as the other endpoints) and see the vehicle
    (`check_visible(request, vehicle)`: its groups, fleet/groups.py)."""

    @app.get(
        "/api/v1/vehicles/{vehicle}/edr",
        dependencies=reader,
        summary="A vehicle's event data recorder windows with their summaries, newest first",
    )
    async def get_edr_windows(
        vehicle: str,
        request: Request,
        limit: int = Query(100, ge=1, le=10_000, description="most windows returned"),
    ) -> JSONResponse:
        await check_visible(request, vehicle)
        return JSONResponse(await run_in_threadpool(store.windows, vehicle, limit))

    @app.get(
        "/api/v1/vehicles/{vehicle}/edr/{edr_id}",
        dependencies=reader,
        summary="One event data recorder window: summary, delta-v series, complete",
    )
    async def get_edr_window(
        vehicle: str,
        request: Request,
        edr_id: int = FastPath(ge=1, le=ID_MAX, description="the window's id"),
    ) -> JSONResponse:
        await check_visible(request, vehicle)
        found = await run_in_threadpool(store.window, vehicle, edr_id)
        if found is None:
            raise HTTPException(404, f"no window {edr_id} of {vehicle}")
        return JSONResponse(found)
