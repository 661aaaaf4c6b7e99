"""PostgreSQL's day partitions of the headings table, on the real server (a schema per test)."""

from __future__ import annotations

import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import pytest
from sqlalchemy import Column, MetaData, PrimaryKeyConstraint, Table, create_engine, insert

from gyrogate.fleet import partitions
from gyrogate.fleet.db import FleetDB, headings

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_records import OLD_COMMANDS_TABLE_DDL, PG_URL, pg_schema, pg_unavailable, wire
from _fleet_records import valid_rows as rows

PG_WHY_NOT = pg_unavailable()
pytestmark = pytest.mark.skipif(bool(PG_WHY_NOT), reason=PG_WHY_NOT or "")
NOW = float(int(time.time()))
DAY = 86400
TODAY = int(NOW // DAY)


@pytest.fixture
def schema():
    with pg_schema() as name:
        yield name


@pytest.fixture
def db(schema):
    fleet = FleetDB.open(PG_URL, pg_schema=schema)
    yield fleet
    fleet.close()


def days(db) -> set[int]:
    with db.engine.connect() as conn:
        return partitions.existing_days(conn)


def sql(db, text: str):
    with db.engine.connect() as conn:
        return conn.exec_driver_sql(text).all()


def test_headings_is_partitioned_and_the_next_days_exist_ahead(schema):
    # the days ahead of the open's own clock (a run may cross midnight after the import)
    before = partitions.day_of(time.time())
    db = FleetDB.open(PG_URL, pg_schema=schema)
    after = partitions.day_of(time.time())
    try:
        assert sql(db, "SELECT relkind FROM pg_class WHERE oid = to_regclass('headings')") == [
            ("p",)
        ]
        assert any({d, d + 1, d + 2} <= days(db) for d in {before, after})
    finally:
        db.close()


def test_a_record_of_a_day_without_partition_creates_it(db):
    old = NOW - 40 * DAY
    assert TODAY - 40 not in days(db)
    assert db.insert_rows(rows([wire(seq=1, t_s=old), wire(seq=2, t_s=NOW)])).inserted == 2
    assert TODAY - 40 in days(db)
    assert [r["seq"] for r in db.track("car-001", old - 1, old + 1)] == [1]


def test_a_duplicate_resent_after_a_day_boundary_is_not_stored_twice(db):
    midnight = (TODAY - 1) * DAY  # yesterday 00:00
    first = wire(seq=7, t_s=midnight - 1)  # 23:59:59 of the day before
    assert db.insert_rows(rows([first])).inserted == 1
    # The same key again, stamped anew by its gateway after midnight: another day's partition.
    again = wire(seq=7, t_s=midnight + 5)
    result = db.insert_rows(rows([again, wire(seq=8, t_s=midnight + 6)]))
    assert (result.inserted, result.duplicates) == (1, 1)
    assert sorted(s for _, s, _ in db.stored_keys()) == [7, 8]
    assert db.count() == 2
    (stored,) = [r for r in db.track("car-001", None, None) if r["seq"] == 7]
    assert stored["t"] == first["t"]


def test_retention_drops_whole_day_partitions_and_their_keys(db):
    noon = (TODAY - 1) * DAY + 43200  # yesterday noon: no record in the future
    db.insert_rows(rows([wire(seq=i, t_s=noon - DAY * (6 - i)) for i in range(7)]))
    gone = {TODAY - 7, TODAY - 6, TODAY - 5}
    before = days(db)
    assert gone <= before
    # Cutoff 3.5 days back, 00:00 of TODAY - 4: the days before it go whole.
    assert db.retention(3.5 * DAY, now_s=noon) == 3
    after = days(db)
    assert min(after) == TODAY - 4 and before - after == gone
    assert sorted(s for _, s, _ in db.stored_keys()) == [3, 4, 5, 6]
    assert sql(db, "SELECT count(*) FROM heading_keys") == [(4,)]
    assert db.latest("car-001")["seq"] == 6
    # A partition this process still believes in was dropped elsewhere: found again, stored.
    db._days.add(TODAY - 7)
    assert db.insert_rows(rows([wire(seq=100, t_s=noon - DAY * 6)])).inserted == 1
    assert db.retention(3.5 * DAY, now_s=noon) == 1


def test_concurrent_writers_create_a_new_day_once(db):
    errors = []

    def write(offset: int) -> None:
        try:
            for k in range(10):  # both on the same new days at the same time
                dbs[offset].insert_rows(
                    rows([wire(seq=offset * 100 + k, t_s=NOW - DAY * (20 + k))])
                )
        except Exception as exc:  # collected for the assertion below
            errors.append(exc)

    dbs = [FleetDB.open(PG_URL, pg_schema=_schema_of(db)) for _ in range(2)]
    threads = [threading.Thread(target=write, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for d in dbs:
        d.close()
    assert errors == []
    assert db.count() == 20


def test_workers_started_together_on_an_empty_schema_all_open_it(schema):
    """systemd or the supervisor starts N workers at once: each creates the missing tables,
    and none may fail on another's CREATE TABLE (a worker that did never subscribed)."""
    from gyrogate.fleet.events import EventStore

    n = 6
    barrier = threading.Barrier(n)
    errors: list[BaseException] = []
    opened: list[FleetDB] = []

    def start() -> None:
        barrier.wait(30)
        try:
            fleet = FleetDB.open(PG_URL, pg_schema=schema)
            opened.append(fleet)
            EventStore(fleet.engine)
        except Exception as exc:  # collected for the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=start) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    for fleet in opened:
        fleet.close()
    assert errors == []
    assert len(opened) == n


def _schema_of(db) -> str:
    return sql(db, "SELECT current_schema()")[0][0]


def test_an_unpartitioned_table_is_migrated_with_its_records(schema):
    # The table as earlier versions created it: primary key (vehicle, seq), no partitions.
    engine = create_engine(PG_URL, connect_args={"options": f"-c search_path={schema}"})
    old = MetaData()
    legacy = Table(
        "headings",
        old,
        *[Column(c.name, c.type, nullable=c.nullable) for c in headings.columns],
        PrimaryKeyConstraint("vehicle", "seq", name="headings_pk"),
    )
    old.create_all(engine)
    records = rows([wire(seq=i, t_s=NOW - DAY * i) for i in range(5)])

    with engine.begin() as conn:
        conn.execute(
            insert(legacy),
            [dict(r, t=datetime.fromtimestamp(r["t"], UTC), ingested_at=datetime.now(UTC))
             for r in records],
        )  # fmt: skip
    engine.dispose()
    db = FleetDB.open(PG_URL, pg_schema=schema)
    try:
        assert sql(db, "SELECT relkind FROM pg_class WHERE oid = to_regclass('headings')") == [
            ("p",)
        ]
        assert sorted(s for _, s, _ in db.stored_keys()) == [0, 1, 2, 3, 4]
        assert {TODAY - i for i in range(5)} <= days(db)
        # The keys came along: the old records are still refused as duplicates.
        result = db.insert_rows(records)
        assert (result.inserted, result.duplicates) == (0, 5)
        assert sql(
            db, "SELECT count(*) FROM pg_class WHERE relname = 'headings_unpartitioned'"
        ) == [(0,)]
    finally:
        db.close()
    # Opening again does nothing more.
    FleetDB.open(PG_URL, pg_schema=schema).close()


def test_fleet_processes_started_together_on_an_old_commands_table_rebuild_it_once(schema):
    """The (id, vehicle) key's rebuild of an earlier version's vehicle_commands, by several
    processes starting at once: one rebuilds, the others wait and find it done."""
    from gyrogate.fleet.command_store import ensure_commands_table, pending_commands

    first = FleetDB.open(PG_URL, pg_schema=schema)
    with first.engine.begin() as conn:
        conn.exec_driver_sql("DROP TABLE IF EXISTS vehicle_commands")
        conn.exec_driver_sql(OLD_COMMANDS_TABLE_DDL)
        conn.exec_driver_sql(
            "INSERT INTO vehicle_commands (id, vehicle, kind, until_unix_s, issued_at, operator)"
            f" VALUES ('old-1', 'car-001', 'live_tracking', {NOW + 600}, "
            "'2026-01-01 00:00:00', 'boss')"
        )
    first.close()
    n = 4
    fleets = [FleetDB.open(PG_URL, pg_schema=schema) for _ in range(n)]
    barrier = threading.Barrier(n)
    errors: list[BaseException] = []

    def start(fleet: FleetDB) -> None:
        barrier.wait(30)
        try:
            ensure_commands_table(fleet)
        except Exception as exc:  # collected for the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=start, args=(f,)) for f in fleets]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    try:
        assert errors == []
        assert [c["id"] for c in pending_commands(fleets[0], "car-001", NOW)] == ["old-1"]
    finally:
        for fleet in fleets:
            fleet.close()
