"""PostgreSQL: the headings table partitioned by day, behind a key table that refuses duplicates.

A partitioned table's unique keys must contain its partition key (`t`), so `(vehicle, seq)`
can no longer be the primary key of `headings` itself: a record resent with another `t` (a
gateway that stamped it again, a day later) would land in another partition and be stored
twice. So `heading_keys (vehicle, seq) PRIMARY KEY` stands in front: a batch's rows go into
`headings` only where their key was new (one statement: the key insert's RETURNING feeds the
row insert), and duplicates are refused across partitions. The key table holds three narrow
columns; its B-tree replaces the old primary key's, so a record still costs two B-tree
entries (the key, and `(vehicle, t)` in its partition).

- Partitions `headings_pYYYYMMDD` hold [day 00:00 UTC, next day). `ensure_days` creates
  missing ones (under an advisory lock, so concurrent workers do not race on the catalog);
  the writer creates the next days ahead, and a batch with a record of a day that has no
  partition yet (a backlog from a gateway that was offline, an old import) creates it first.
- Retention drops whole day partitions that lie entirely before the cutoff (a day is its
  granularity), and deletes those days' keys from the key table.
- `migrate` turns an unpartitioned `headings` (what earlier versions created) into this, in
  one transaction.

SQLite stays unpartitioned (db.py).
"""

from __future__ import annotations

from collections.abc import Iterable
from datetime import UTC, datetime

from sqlalchemy import Connection, Engine, MetaData, Table

DAY_S = 86400
# Any fixed number: the advisory lock that serialises partition DDL of this schema.
_DDL_LOCK = 0x67796667
_PREFIX = "headings_p"


def day_of(t_s: float) -> int:
    """Days since the epoch (UTC) of a Unix time."""
    return int(t_s // DAY_S)


def partition_name(day: int) -> str:
    return _PREFIX + datetime.fromtimestamp(day * DAY_S, tz=UTC).strftime("%Y%m%d")


def _day_of_name(name: str) -> int | None:
    try:
        dt = datetime.strptime(name[len(_PREFIX) :], "%Y%m%d").replace(tzinfo=UTC)
    except ValueError:
        return None
    return day_of(dt.timestamp())


def _bound(day: int) -> str:
    return datetime.fromtimestamp(day * DAY_S, tz=UTC).strftime("'%Y-%m-%d 00:00:00+00'")


def create_tables(conn: Connection, columns_sql: str) -> None:
    """The partitioned headings table and the key table (IF NOT EXISTS)."""
    conn.exec_driver_sql(
        f"CREATE TABLE IF NOT EXISTS headings ({columns_sql}) PARTITION BY RANGE (t)"
    )
    # Propagated to every partition, present and future: the track query's index.
    conn.exec_driver_sql("CREATE INDEX IF NOT EXISTS headings_vehicle_t ON headings (vehicle, t)")
    conn.exec_driver_sql(
        "CREATE TABLE IF NOT EXISTS heading_keys (vehicle varchar(64) NOT NULL, "
        "seq bigint NOT NULL, t timestamptz NOT NULL, "
        "CONSTRAINT heading_keys_pk PRIMARY KEY (vehicle, seq))"
    )
    # Retention's range on t: keys arrive in about t order, BRIN costs next to nothing.
    conn.exec_driver_sql("CREATE INDEX IF NOT EXISTS heading_keys_t ON heading_keys USING brin (t)")


def relkind(conn: Connection, table: str) -> str | None:
    """'p' partitioned, 'r' a plain table, None: no such table on the search path."""
    row = conn.exec_driver_sql(
        "SELECT c.relkind FROM pg_class c WHERE c.oid = to_regclass(%(t)s)", {"t": table}
    ).first()
    return None if row is None else str(row[0])


def lock_ddl(conn: Connection) -> None:
    """Serialise the DDL of this schema (tables, partitions) until the transaction ends."""
    conn.exec_driver_sql(
        "SELECT pg_advisory_xact_lock(%(k)s, hashtext(current_schema()))", {"k": _DDL_LOCK}
    )


def create_missing_tables(
    engine: Engine, metadata: MetaData, tables: list[Table] | None = None
) -> None:
    """metadata.create_all, serialised between processes on PostgreSQL: workers started
    together (systemd, the supervisor) would otherwise race on CREATE TABLE IF NOT EXISTS,
    and the loser fails on pg_type's unique index."""
    if engine.dialect.name != "postgresql":
        metadata.create_all(engine, tables=tables, checkfirst=True)
        return
    with engine.begin() as conn:
        lock_ddl(conn)
        metadata.create_all(conn, tables=tables, checkfirst=True)


def existing_days(conn: Connection) -> set[int]:
    rows = conn.exec_driver_sql(
        "SELECT c.relname FROM pg_inherits i JOIN pg_class c ON c.oid = i.inhrelid "
        "WHERE i.inhparent = to_regclass('headings')"
    )
    return {d for (name,) in rows if (d := _day_of_name(name)) is not None}


def ensure_days(conn: Connection, days: Iterable[int]) -> set[int]:
    """Create the partitions of `days` that do not exist; returns every existing day.
    Run inside a transaction (the advisory lock is held until it ends)."""
    lock_ddl(conn)
    have = existing_days(conn)
    for day in sorted(set(days) - have):
        conn.exec_driver_sql(
            f"CREATE TABLE IF NOT EXISTS {partition_name(day)} PARTITION OF headings "
            f"FOR VALUES FROM ({_bound(day)}) TO ({_bound(day + 1)})"
        )
        have.add(day)
    return have


def drop_before(conn: Connection, cutoff_s: float) -> int:
    """Drop the partitions entirely before cutoff_s and their keys; the records removed."""
    lock_ddl(conn)
    first_kept = day_of(cutoff_s)  # the day holding the cutoff is kept whole
    old = sorted(d for d in existing_days(conn) if d < first_kept)
    if not old:
        return 0
    removed = conn.exec_driver_sql(
        f"DELETE FROM heading_keys WHERE t < {_bound(old[-1] + 1)}"
    ).rowcount
    for day in old:
        conn.exec_driver_sql(f"DROP TABLE {partition_name(day)}")
    return int(removed)


def migrate(conn: Connection, columns_sql: str, columns: list[str]) -> int:
    """An unpartitioned headings table (earlier versions) into day partitions and the key
    table, in the caller's transaction; returns the records moved."""
    lock_ddl(conn)
    if relkind(conn, "headings") != "r":
        return 0  # another process migrated it meanwhile
    conn.exec_driver_sql("ALTER TABLE headings RENAME TO headings_unpartitioned")
    # Its constraint and index names would collide with the new table's.
    conn.exec_driver_sql(
        "ALTER TABLE headings_unpartitioned RENAME CONSTRAINT headings_pk TO headings_old_pk"
    )
    conn.exec_driver_sql("ALTER INDEX IF EXISTS headings_vehicle_t RENAME TO headings_old_vt")
    conn.exec_driver_sql("ALTER INDEX IF EXISTS headings_t RENAME TO headings_old_t")
    create_tables(conn, columns_sql)
    days = [
        int(d)
        for (d,) in conn.exec_driver_sql(
            "SELECT DISTINCT floor(extract(epoch FROM t) / 86400) FROM headings_unpartitioned"
        )
    ]
    ensure_days(conn, days)
    cols = ", ".join(columns)
    moved = conn.exec_driver_sql(
        f"INSERT INTO headings ({cols}) SELECT {cols} FROM headings_unpartitioned"
    ).rowcount
    conn.exec_driver_sql(
        "INSERT INTO heading_keys (vehicle, seq, t) "
        "SELECT vehicle, seq, t FROM headings_unpartitioned"
    )
    conn.exec_driver_sql("DROP TABLE headings_unpartitioned")
    return int(moved)
