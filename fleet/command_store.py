"""The commands to vehicles, one store for both deliveries (MQTT and the HTTP answers).

The table `vehicle_commands`: one row per command an operator gave (or the fleet made: the
`edr_ack` of a window stored whole over HTTP), with its car's acknowledgement once it came.
`record_command` writes a live-tracking command, `record_edr_ack` the acknowledgement of an
event data recorder window (fleet/edr.py; its id `edr-<edr_id>` is the MQTT path's, so the
row's key is (vehicle, id)),
`pending_commands` lists those of a vehicle neither acknowledged nor expired (what an HTTP
ingest answer carries), `record_ack` writes an acknowledgement however it arrived, checked
against the vehicle that sent it (the broker's topic, or the HTTP token). `command_message`
is the JSON object the car receives, the same on either path (uplink/commands.py).
"""

from __future__ import annotations

import json
import math
import uuid
import weakref
from typing import Any

from sqlalchemy import Boolean, Column, Double, String, Table, inspect, select, update
from sqlalchemy.engine import Engine

from gyrogate.fleet import partitions
from gyrogate.fleet.db import TS, FleetDB, _utc, metadata
from gyrogate.fleet.edr import ACK_ID_PREFIX, EDR_ACK_EXPIRY_S, ack_command, edr_id_of_ack
from gyrogate.fleet.wire_decode import ensure_table
from gyrogate.log import get_logger
from gyrogate.vehicle_id import vehicle_id_problem

log = get_logger("gyrogate.fleet.commands")
MAX_MINUTES = 240  # the car refuses more than 4 h (uplink.commands.MAX_LIVE_S)

vehicle_commands = Table(
    "vehicle_commands",
    metadata,
    Column("id", String(64), primary_key=True),
    # in the key: every car's first window is edr-1
    Column("vehicle", String(64), primary_key=True, index=True),
    Column("kind", String(32), nullable=False),
    Column("until_unix_s", Double, nullable=False),
    Column("issued_at", TS, nullable=False),
    Column("operator", String(64), nullable=False),
    Column("acked_at", TS, nullable=True),
    Column("accepted", Boolean, nullable=True),
    Column("reason", String(200), nullable=True),
)


# engines whose table has the (vehicle, id) key, in this process (weak: an id may be reused)
_keyed: weakref.WeakSet[Engine] = weakref.WeakSet()


def ensure_commands_table(db: FleetDB) -> None:
    """`vehicle_commands`, created when missing; one an earlier version made, keyed by id
    alone, is rebuilt with the (id, vehicle) key, its rows kept (else the second vehicle's
    edr-1 could not be written)."""
    ensure_table(db, vehicle_commands)
    if db.engine in _keyed:
        return
    pk = inspect(db.engine).get_pk_constraint(vehicle_commands.name)
    if sorted(pk["constrained_columns"]) != ["id", "vehicle"]:
        names = ", ".join(c.name for c in vehicle_commands.columns)
        with db.engine.begin() as conn:
            if conn.dialect.name == "postgresql":
                # Two processes starting on the old table: the second waits here, then finds
                # the table rebuilt.
                partitions.lock_ddl(conn)
                pk = inspect(conn).get_pk_constraint(vehicle_commands.name)
                if sorted(pk["constrained_columns"]) == ["id", "vehicle"]:
                    _keyed.add(db.engine)
                    return
            for index in vehicle_commands.indexes:
                conn.exec_driver_sql(f"DROP INDEX IF EXISTS {index.name}")
            conn.exec_driver_sql("ALTER TABLE vehicle_commands RENAME TO vehicle_commands_old")
            if db.engine.dialect.name == "postgresql" and pk.get("name"):
                # PostgreSQL's constraint names are the schema's: the new key wants it
                conn.exec_driver_sql(
                    f"ALTER TABLE vehicle_commands_old RENAME CONSTRAINT {pk['name']} "
                    "TO vehicle_commands_old_pkey"
                )
            vehicle_commands.create(conn)
            conn.exec_driver_sql(
                f"INSERT INTO vehicle_commands ({names}) SELECT {names} FROM vehicle_commands_old"
            )
            conn.exec_driver_sql("DROP TABLE vehicle_commands_old")
        log.info("vehicle_commands rebuilt with the (id, vehicle) key")
    _keyed.add(db.engine)


def minutes_problem(minutes: Any) -> str | None:
    if isinstance(minutes, bool) or not isinstance(minutes, int | float):
        return f"minutes must be a number, got {minutes!r}"
    if not math.isfinite(minutes) or not 1 <= minutes <= MAX_MINUTES:
        return f"minutes must be 1..{MAX_MINUTES}, got {minutes!r}"
    return None


class AckInvalid(ValueError):
    """An acknowledgement that is not one (not an object, another vehicle's, no id...)."""


def command_message(row: Any) -> dict[str, Any]:
    """The command as the car receives it (the MQTT payload, the HTTP answer's item)."""
    edr_id = edr_id_of_ack(row["id"]) if row["kind"] == "edr_ack" else None
    if edr_id is not None:
        return ack_command(row["vehicle"], edr_id)
    return {
        "v": 1,
        "id": row["id"],
        "vehicle": row["vehicle"],
        "kind": row["kind"],
        "until_unix_s": round(float(row["until_unix_s"]), 3),
    }


def record_command(
    db: FleetDB, vehicle: str, minutes: float, operator: str, now_s: float
) -> dict[str, Any]:
    """Write a live-tracking command of `minutes` from now to the store; its message."""
    problem = vehicle_id_problem(vehicle) or minutes_problem(minutes)
    if problem:
        raise ValueError(problem)
    ensure_commands_table(db)
    row = {
        "id": uuid.uuid4().hex,
        "vehicle": vehicle,
        "kind": "live_tracking",
        "until_unix_s": round(now_s + 60.0 * float(minutes), 3),
    }
    with db.engine.begin() as conn:
        conn.execute(
            vehicle_commands.insert().values(**row, issued_at=_utc(now_s), operator=operator)
        )
    return command_message(row)


def record_edr_ack(db: FleetDB, vehicle: str, edr_id: int, now_s: float) -> dict[str, Any]:
    """Write the edr_ack of a window stored whole (pending for EDR_ACK_EXPIRY_S); its
    message. A window completed again (the car sent it again: it never had the command)
    makes the command pending anew, whatever answer the car gave before."""
    ensure_commands_table(db)
    c = vehicle_commands.c
    cid = f"{ACK_ID_PREFIX}{edr_id}"
    values = {
        "kind": "edr_ack",
        "until_unix_s": round(now_s + EDR_ACK_EXPIRY_S, 3),
        "issued_at": _utc(now_s),
        "operator": "fleet",
        "acked_at": None,
        "accepted": None,
        "reason": None,
    }
    with db.engine.begin() as conn:
        again = conn.execute(
            update(vehicle_commands).where(c.id == cid, c.vehicle == vehicle).values(**values)
        ).rowcount
        if not again:
            conn.execute(vehicle_commands.insert().values(id=cid, vehicle=vehicle, **values))
    return ack_command(vehicle, edr_id)


def pending_commands(db: FleetDB, vehicle: str, now_s: float, limit: int = 4) -> list[dict]:
    """The vehicle's commands not yet acknowledged and not expired, newest first."""
    ensure_commands_table(db)
    c = vehicle_commands.c
    q = (
        select(vehicle_commands)
        .where(c.vehicle == vehicle, c.acked_at.is_(None), c.until_unix_s > now_s)
        .order_by(c.issued_at.desc())
        .limit(limit)
    )
    with db.engine.connect() as conn:
        return [command_message(r._mapping) for r in conn.execute(q)]


def record_ack(db: FleetDB, vehicle: str, payload: bytes, now_s: float) -> str | None:
    """Write one acknowledgement (uplink/commands.py's JSON) sent as `vehicle` (the broker's
    topic or the HTTP token says who); the command's id when it named one of the vehicle's
    commands, else None.
    AckInvalid: not an acknowledgement; SQLAlchemyError: not recorded (the car sends again)."""
    try:
        ack = json.loads(payload)
    except (ValueError, UnicodeDecodeError, RecursionError):
        raise AckInvalid("not JSON") from None
    if not (
        isinstance(ack, dict)
        and ack.get("vehicle") == vehicle
        and isinstance(ack.get("id"), str)
        and isinstance(ack.get("accepted"), bool)
    ):
        raise AckInvalid("needs vehicle (the sender's), id and accepted")
    reason = ack.get("reason")
    ensure_commands_table(db)
    with db.engine.begin() as conn:
        done = conn.execute(
            update(vehicle_commands)
            .where(vehicle_commands.c.id == ack["id"], vehicle_commands.c.vehicle == vehicle)
            .values(
                acked_at=_utc(now_s),
                accepted=ack["accepted"],
                reason=str(reason)[:200] if reason is not None else None,
            )
        ).rowcount
    return ack["id"] if done else None
