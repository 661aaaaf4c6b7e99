"""The same schema and BlockStore on the real PostgreSQL server (127.0.0.1:5432, database test).

Each test works in a schema of its own (gg_storage_<random>), dropped afterwards, because other
tests and people use the same database. GYROGATE_TEST_PG_URL overrides the server URL.
"""

import os
import uuid

import numpy as np
import pytest
from sqlalchemy import text

from gyrogate.records import GpsFix, HeadingRecord
from gyrogate.storage import BlockStore, make_engine, migrate
from gyrogate.storage.migrations import HEAD, Step, current_version, schema_differences

PG_URL = os.environ.get("GYROGATE_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def _reachable() -> str | None:
    try:
        import psycopg
    except ImportError:
        return "psycopg is not installed (pip install 'gyrogate[postgres]')"
    dsn = PG_URL.replace("postgresql+psycopg://", "postgresql://")
    try:
        psycopg.connect(dsn, connect_timeout=3).close()
    except psycopg.Error as e:
        return f"PostgreSQL at {PG_URL} is unreachable: {str(e).strip().splitlines()[0]}"
    return None


_why_not = _reachable()
pytestmark = pytest.mark.skipif(_why_not is not None, reason=_why_not or "")


@pytest.fixture
def pg_schema():
    name = f"gg_storage_{uuid.uuid4().hex[:12]}"
    admin = make_engine(PG_URL)
    with admin.begin() as conn:
        conn.execute(text(f"CREATE SCHEMA {name}"))
    try:
        yield name
    finally:
        with admin.begin() as conn:
            conn.execute(text(f"DROP SCHEMA {name} CASCADE"))
        admin.dispose()


def block_for(seq: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seq)
    words = rng.integers(0, 1 << 16, size=(40, 12), dtype=np.uint16)
    return words, 1.765e9 + (seq * 40 + np.arange(40)) / 240.0 + rng.normal(0, 1e-5, 40)


def record(i: int) -> HeadingRecord:
    return HeadingRecord(
        "car-007", 1.765e9 + i, 48.1, 11.5, 10.0, 90.0, (i * 11.0) % 360, 0.5, 1.0, -0.5,
        (0.01, 0.02, float("nan")), True, True, "fused",
    )  # fmt: skip


def test_migrations_from_v1_on_postgres(pg_schema):
    engine = make_engine(PG_URL, pg_schema=pg_schema)
    assert migrate(engine, target=1) == (0, 1)
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO headings (vehicle, seq, v, t_s, heading_deg, mag_ok, gps_ok, method)"
                " VALUES ('car-007', 3, 1, 1765000000.0, 42.0, true, false, 'paper')"
            )
        )
        conn.execute(
            text(
                "INSERT INTO outbox (vehicle, seq, enqueued_s, attempts, parked)"
                " VALUES ('car-007', 3, 1765000000.0, 0, false)"
            )
        )
    assert migrate(engine) == (1, HEAD)
    with engine.connect() as conn:
        assert schema_differences(conn) == []
        # Nothing leaked into the server's default schema.
        assert conn.execute(text("SELECT current_schema()")).scalar() == pg_schema
    engine.dispose()
    with BlockStore.open(PG_URL, pg_schema=pg_schema) as store:
        (entry,) = store.outbox_peek()
        assert entry.key == ("car-007", 3) and entry.record.heading_deg == 42.0
        assert store.add_heading_record(record(0)).seq == 4


def test_failed_step_rolls_back_on_postgres(pg_schema):
    def broken(conn):
        conn.execute(text("CREATE TABLE half_done (x INTEGER)"))
        raise RuntimeError("interrupted")

    from gyrogate.storage.migrations import STEPS

    engine = make_engine(PG_URL, pg_schema=pg_schema)
    with pytest.raises(RuntimeError):
        migrate(engine, steps=(*STEPS, Step(HEAD + 1, "broken", broken)))
    with engine.connect() as conn:
        assert current_version(conn) == HEAD
        assert schema_differences(conn) == []
        assert conn.execute(text("SELECT to_regclass('half_done')")).scalar() is None
    engine.dispose()


def test_blockstore_on_postgres(pg_schema):
    with BlockStore.open(PG_URL, pg_schema=pg_schema) as store:
        for i in range(1, 6):
            assert store.append_block(*block_for(i)) == i
        saved = [store.add_heading_record(record(i)) for i in range(3)]
        store.add_fixes([GpsFix(1.765e9, 48.1, 11.5, 500.0, 3.0, 45.0, True, 1.1, 9)])
        store.outbox_ack(saved[:1])
        assert store.size().db_file_bytes > 0
    with BlockStore.open(PG_URL, pg_schema=pg_schema) as store:
        got = list(store.iter_blocks())
        assert [b.seq for b in got] == [1, 2, 3, 4, 5]
        for b in got:
            words, t = block_for(b.seq)
            assert np.array_equal(b.words, words) and b.t_s.tobytes() == t.tobytes()
        assert store.next_block_seq == 6
        assert [e.record.seq for e in store.outbox_peek()] == [2, 3]
        assert np.isnan(store.outbox_peek()[0].record.gyro_bias_dps[2])
        assert store.fixes()[0].num_sats == 9
        # A damaged row is caught by the checksum here too.
        with store.engine.begin() as conn:
            conn.execute(
                text("UPDATE blocks SET words = overlay(words placing '\\x00' from 5) WHERE seq=2")
            )
        assert store.verify_blocks() == [2]
        # Retention: over the bound, the oldest blocks go; unsent records stay.
        # (PostgreSQL sizes are whole pages and do not shrink before VACUUM, so retention
        # removes what the excess is worth in blocks, in one round.)
        store.low_water = 1.0
        store.max_bytes = store.size().used_bytes - 2 * 1400
        assert store.enforce_retention() > 0
        lo, hi = store.block_seq_range()
        assert (lo, hi) == (4, 5)  # 2800 bytes over: three blocks of 1344
        assert store.outbox_count() == 2
