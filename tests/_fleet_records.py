"""Helpers of the fleet tests: wire records, a private PostgreSQL schema, waiting."""

from __future__ import annotations

import contextlib
import json
import os
import time
import uuid
from collections.abc import Iterator

from gyrogate.records import HeadingRecord

PG_URL = os.environ.get("GYROGATE_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def wire(vehicle: str = "car-001", seq: int = 0, t_s: float | None = None, **fields) -> dict:
    """A valid version-1 wire record; keyword arguments override wire keys."""
    fields.setdefault("seq", seq)
    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) else 0
    rec = HeadingRecord(
        vehicle=vehicle,
        seq=seq,
        t_unix_s=time.time() if t_s is None else t_s,
        lat_deg=48.137 + (seq % 1000) * 1e-5,
        lon_deg=11.575,
        speed_mps=12.5,
        cog_deg=87.0,
        heading_deg=88.5,
        heading_sigma_deg=0.8,
        pitch_deg=1.5,
        roll_deg=-0.5,
        gyro_bias_dps=(0.01, -0.02, 0.003),
        mag_ok=True,
        gps_ok=True,
        method="fused",
    ).to_wire()
    rec.update(fields)
    return rec


def batch(records: list[dict]) -> bytes:
    return json.dumps(records, separators=(",", ":")).encode()


def pg_unavailable() -> str | None:
    """Why PostgreSQL cannot be used (None: it can)."""
    try:
        import psycopg
    except ImportError:
        return "psycopg is not installed"
    try:
        with psycopg.connect(
            PG_URL.replace("postgresql+psycopg://", "postgresql://"), connect_timeout=3
        ):
            return None
    except Exception as exc:
        return f"PostgreSQL at {PG_URL} unreachable: {exc}"


@contextlib.contextmanager
def pg_schema() -> Iterator[str]:
    """A fresh schema, dropped afterwards (other engineers share the database)."""
    import psycopg

    name = f"gg_fleet_{uuid.uuid4().hex[:12]}"
    dsn = PG_URL.replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(dsn, autocommit=True) as conn:
        conn.execute(f"CREATE SCHEMA {name}")
    try:
        yield name
    finally:
        with psycopg.connect(dsn, autocommit=True) as conn:
            conn.execute(f"DROP SCHEMA IF EXISTS {name} CASCADE")


def wait_for(pred, timeout_s: float = 15.0, what: str = "condition") -> None:
    """Poll `pred` until true; a generous timeout, never a timing assertion."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def valid_rows(records: list[dict], vehicle: str = "car-001") -> list[dict]:
    """Wire records validated into database rows (every one must be valid)."""
    from gyrogate.fleet.schema import Limits, validate_batch

    result = validate_batch(batch(records), vehicle, Limits(10**8, 10**6))
    assert result.rejects == []
    return result.rows


# vehicle_commands as earlier versions created it (the key is the id alone), for the tests of
# its rebuild
OLD_COMMANDS_TABLE_DDL = (
    "CREATE TABLE vehicle_commands (id VARCHAR(64) PRIMARY KEY, vehicle VARCHAR(64) "
    "NOT NULL, kind VARCHAR(32) NOT NULL, until_unix_s DOUBLE PRECISION NOT NULL, "
    "issued_at TIMESTAMP NOT NULL, operator VARCHAR(64) NOT NULL, acked_at TIMESTAMP, "
    "accepted BOOLEAN, reason VARCHAR(200))"
)
