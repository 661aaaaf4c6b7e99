"""Versioned schema: numbered migration steps and the `schema_version` table.

A database records every step applied to it (one row per version). Opening a database runs
the missing steps in order, each in its own transaction (DDL is transactional on SQLite as
this package drives it, and on PostgreSQL), so a newer daemon opens an older card's database
and an interrupted upgrade leaves the last complete version. A database newer than this code
is refused (SchemaTooNewError) rather than written to.

Steps are frozen once released: each one spells out its own DDL and never refers to
schema.py, which describes only the latest version.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from sqlalchemy import (
    BigInteger,
    Boolean,
    Column,
    Connection,
    Double,
    Engine,
    ForeignKey,
    ForeignKeyConstraint,
    Integer,
    LargeBinary,
    MetaData,
    PrimaryKeyConstraint,
    String,
    Table,
    Text,
    inspect,
    text,
)

from gyrogate.log import get_logger
from gyrogate.storage.engine import writer
from gyrogate.storage.errors import SchemaTooNewError

log = get_logger("gyrogate.storage.migrations")

_RowId = BigInteger().with_variant(Integer(), "sqlite")


@dataclass(frozen=True)
class Step:
    version: int
    description: str
    apply: Callable[[Connection], None]


def _v1_tables() -> MetaData:
    md = MetaData()
    Table(
        "schema_version",
        md,
        Column("version", Integer, primary_key=True, autoincrement=False),
        Column("description", Text, nullable=False),
        Column("applied_s", Double, nullable=False),
    )
    Table(
        "counters",
        md,
        Column("name", String(100), primary_key=True),
        Column("value", BigInteger, nullable=False),
    )
    Table(
        "config_snapshots",
        md,
        Column("id", _RowId, primary_key=True, autoincrement=True),
        Column("digest", String(64), nullable=False, unique=True),
        Column("created_s", Double, nullable=False),
        Column("rate_hz", Double, nullable=False),
        Column("sample_rate_hz", Double, nullable=False),
        Column("gyro_range_dps", Integer, nullable=False),
        Column("filter_taps", Integer, nullable=False),
        Column("mounting", String(32), nullable=False),
    )
    Table(
        "blocks",
        md,
        Column("seq", _RowId, primary_key=True, autoincrement=False),
        Column("t_first_s", Double, nullable=False),
        Column("t_last_s", Double, nullable=False),
        Column("n_frames", Integer, nullable=False),
        Column("words", LargeBinary, nullable=False),
        Column("t_s", LargeBinary, nullable=False),
        Column("crc32", BigInteger, nullable=False),
        Column("config_id", _RowId, ForeignKey("config_snapshots.id"), nullable=True),
    )
    Table(
        "fixes",
        md,
        Column("id", _RowId, primary_key=True, autoincrement=True),
        Column("t_s", Double, nullable=False),
        Column("lat_deg", Double),
        Column("lon_deg", Double),
        Column("alt_m", Double),
        Column("speed_mps", Double),
        Column("course_deg", Double),
        Column("valid", Boolean, nullable=False),
        Column("hdop", Double),
        Column("sats", Integer, nullable=False),
    )
    Table(
        "headings",
        md,
        Column("vehicle", String(64), nullable=False),
        Column("seq", BigInteger, nullable=False),
        Column("v", Integer, nullable=False),
        Column("t_s", Double, nullable=False),
        *(
            Column(name, Double)
            for name in (
                "lat_deg",
                "lon_deg",
                "speed_mps",
                "cog_deg",
                "heading_deg",
                "heading_sigma_deg",
                "pitch_deg",
                "roll_deg",
                "bias_x_dps",
                "bias_y_dps",
                "bias_z_dps",
            )
        ),
        Column("mag_ok", Boolean, nullable=False),
        Column("gps_ok", Boolean, nullable=False),
        Column("method", String(16), nullable=False),
        PrimaryKeyConstraint("vehicle", "seq", name="pk_headings"),
    )
    Table(
        "outbox",
        md,
        Column("vehicle", String(64), nullable=False),
        Column("seq", BigInteger, nullable=False),
        Column("enqueued_s", Double, nullable=False),
        Column("attempts", Integer, nullable=False),
        Column("parked", Boolean, nullable=False),
        PrimaryKeyConstraint("vehicle", "seq", name="pk_outbox"),
        ForeignKeyConstraint(
            ["vehicle", "seq"], ["headings.vehicle", "headings.seq"], name="fk_outbox_headings"
        ),
    )
    return md


def _step1(conn: Connection) -> None:
    _v1_tables().create_all(conn)


def _step2(conn: Connection) -> None:
    # The uplink pump's bookkeeping, and time indexes for export and replay by time range.
    double = Double().compile(dialect=conn.dialect)
    conn.execute(text(f"ALTER TABLE outbox ADD COLUMN last_attempt_s {double}"))
    conn.execute(text("ALTER TABLE outbox ADD COLUMN last_error TEXT"))
    conn.execute(text("CREATE INDEX ix_blocks_t_first_s ON blocks (t_first_s)"))
    conn.execute(text("CREATE INDEX ix_fixes_t_s ON fixes (t_s)"))
    conn.execute(text("CREATE INDEX ix_headings_t_s ON headings (t_s)"))


STEPS: tuple[Step, ...] = (
    Step(1, "blocks, fixes, headings, outbox, config snapshots, counters", _step1),
    Step(2, "outbox attempt bookkeeping; time indexes on blocks, fixes, headings", _step2),
)
HEAD = STEPS[-1].version


def current_version(conn: Connection) -> int:
    """The schema version of the database (0: empty, no gyrogate tables)."""
    if not inspect(conn).has_table("schema_version"):
        return 0
    return int(conn.execute(text("SELECT MAX(version) FROM schema_version")).scalar() or 0)


def _lock(conn: Connection) -> None:
    # Two processes opening one PostgreSQL database at once must not both run a step.
    # (SQLite: BEGIN IMMEDIATE already serialises them.)
    if conn.dialect.name == "postgresql":
        conn.execute(text("SELECT pg_advisory_xact_lock(7270531)"))


def migrate(
    engine: Engine, target: int | None = None, steps: Sequence[Step] = STEPS
) -> tuple[int, int]:
    """Bring the database to `target` (default: the latest version).

    Returns (version before, version after). Raises SchemaTooNewError when the database is
    newer than the steps this code knows.
    """
    known = steps[-1].version
    target = known if target is None else target
    if not 0 <= target <= known:
        raise ValueError(f"target version {target} not in 0..{known}")
    w = writer(engine)
    with w.begin() as conn:
        _lock(conn)
        before = current_version(conn)
    if before > known:
        raise SchemaTooNewError(
            f"database schema version {before} is newer than this gyrogate's {known}"
        )
    version = before
    for step in steps:
        if step.version <= version or step.version > target:
            continue
        with w.begin() as conn:
            _lock(conn)
            if current_version(conn) >= step.version:  # another process did it meanwhile
                version = current_version(conn)
                continue
            step.apply(conn)
            conn.execute(
                text(
                    "INSERT INTO schema_version (version, description, applied_s)"
                    " VALUES (:v, :d, :t)"
                ),
                {"v": step.version, "d": step.description, "t": time.time()},
            )
        log.info("storage.migrated", version=step.version, description=step.description)
        version = step.version
    return before, version


def schema_differences(conn: Connection) -> list[str]:
    """How the database's tables differ from schema.py (empty: they match).

    Compares, per table, the column names, their types as this dialect spells them,
    nullability, the primary key and the index names with their columns.
    """
    from gyrogate.storage.schema import metadata

    insp = inspect(conn)
    dialect = conn.dialect
    out: list[str] = []
    for table in metadata.sorted_tables:
        if not insp.has_table(table.name):
            out.append(f"{table.name}: missing")
            continue
        found = {c["name"]: c for c in insp.get_columns(table.name)}
        want = {c.name: c for c in table.columns}
        for name in sorted(set(want) - set(found)):
            out.append(f"{table.name}.{name}: missing")
        for name in sorted(set(found) - set(want)):
            out.append(f"{table.name}.{name}: not in schema.py")
        for name in sorted(set(want) & set(found)):
            w_type = want[name].type.compile(dialect=dialect)
            f_type = found[name]["type"].compile(dialect=dialect)
            if w_type != f_type:
                out.append(f"{table.name}.{name}: type {f_type}, schema.py says {w_type}")
            w_null = bool(want[name].nullable) and not want[name].primary_key
            f_null = bool(found[name]["nullable"]) and name not in {
                c.name for c in table.primary_key.columns
            }
            if w_null != f_null:
                out.append(f"{table.name}.{name}: nullable {f_null}, schema.py says {w_null}")
        pk = insp.get_pk_constraint(table.name)["constrained_columns"]
        if list(pk) != [c.name for c in table.primary_key.columns]:
            out.append(f"{table.name}: primary key {pk}")
        f_idx = {
            i["name"]: list(i["column_names"])
            for i in insp.get_indexes(table.name)
            if (i["name"] or "").startswith("ix_")
        }
        w_idx = {i.name: [c.name for c in i.columns] for i in table.indexes}
        if f_idx != w_idx:
            out.append(f"{table.name}: indexes {f_idx}, schema.py says {w_idx}")
    return out
