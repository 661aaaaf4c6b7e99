"""Engines for the recording database: a SQLite file on the car, PostgreSQL on the fleet side.

SQLite settings, per connection:
- journal_mode=WAL: readers (status, export) never block the writer and a crash leaves the
  main file consistent; the WAL is replayed or discarded on the next open.
- synchronous=FULL (default): the WAL is fsynced at every commit, so a committed block also
  survives a power cut. NORMAL syncs only at checkpoints: still safe against a process crash
  (kill -9), but a power cut may roll back the last commits. bench/storage.py measures both.
- busy_timeout: a second process (export, status) waits instead of failing at once.
- foreign_keys=ON, and journal_size_limit so a WAL that grew during a long read is trimmed
  back after the next checkpoint.
- Transactions are issued by this module (BEGIN, or BEGIN IMMEDIATE for writers) instead of
  by the sqlite3 module's legacy implicit mode, so DDL is transactional too (migrations).
"""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path
from typing import Literal

from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.engine import URL, make_url

Synchronous = Literal["FULL", "NORMAL", "OFF", "EXTRA"]
BEGIN_OPTION = "gyrogate_begin"
# What make_engine opens: backend -> the drivers installed for it.
SUPPORTED_DRIVERS = {"sqlite": ("pysqlite",), "postgresql": ("psycopg",)}


def database_url_problem(target: str) -> str | None:
    """Why make_engine cannot open `target` (a SQLite path or a database URL), or None."""
    from sqlalchemy.exc import ArgumentError

    if not target.strip():
        return "a database is a SQLite file path or a postgresql+psycopg:// URL, not empty"
    if "://" not in target:
        return None
    try:
        url = make_url(target)
    except ArgumentError:
        return f"{target[:80]!r} is not a database URL"
    drivers = SUPPORTED_DRIVERS.get(url.get_backend_name())
    if drivers is None:
        return (
            f"unsupported database {url.drivername!r}: a SQLite file path (or sqlite:///PATH)"
            " or postgresql+psycopg://user@host/db"
        )
    if url.get_driver_name() not in drivers:
        return f"database driver {url.drivername!r} is not installed: use " + " or ".join(
            f"{url.get_backend_name()}+{d}://" for d in drivers
        )
    return None


def make_engine(
    target: str | os.PathLike[str],
    *,
    synchronous: Synchronous = "FULL",
    busy_timeout_s: float = 5.0,
    max_page_count: int | None = None,
    journal_size_limit_bytes: int = 4 * 1024 * 1024,
    wal_autocheckpoint_pages: int = 1000,
    pg_schema: str | None = None,
    echo: bool = False,
) -> Engine:
    """An engine for a SQLite file path (or sqlite:/// URL) or a postgresql+psycopg:// URL.

    synchronous: SQLite fsync policy (see module doc), default FULL.
    busy_timeout_s: seconds a connection waits for another's lock, default 5.
    max_page_count: SQLite page budget per connection (None: unlimited); a write beyond it
        fails with SQLITE_FULL exactly like a full card, which tests use.
    journal_size_limit_bytes: size the WAL is trimmed to after a checkpoint, default 4 MiB.
    wal_autocheckpoint_pages: WAL pages after which a commit checkpoints, default 1000 (SQLite's).
    pg_schema: PostgreSQL schema put first on the search_path (None: the server default).
    """
    text = os.fspath(target)
    if "://" not in text:
        path = Path(text).expanduser().resolve()
        url = make_url("sqlite+pysqlite://").set(database=str(path))
    else:
        url = make_url(text)
    if url.get_backend_name() == "sqlite":
        return _sqlite_engine(
            url,
            synchronous,
            busy_timeout_s,
            max_page_count,
            journal_size_limit_bytes,
            wal_autocheckpoint_pages,
            echo,
        )
    if url.get_backend_name() == "postgresql":
        connect_args = {}
        if pg_schema is not None:
            if not pg_schema.replace("_", "").isalnum():
                raise ValueError(f"pg_schema {pg_schema!r}: letters, digits and _ only")
            connect_args["options"] = f"-c search_path={pg_schema}"
        return create_engine(url, connect_args=connect_args, pool_pre_ping=True, echo=echo)
    raise ValueError(f"unsupported database URL {url.render_as_string(hide_password=True)}")


def _sqlite_engine(
    url: URL,
    synchronous: Synchronous,
    busy_timeout_s: float,
    max_page_count: int | None,
    journal_size_limit_bytes: int,
    wal_autocheckpoint_pages: int,
    echo: bool,
) -> Engine:
    if synchronous not in ("FULL", "NORMAL", "OFF", "EXTRA"):
        raise ValueError(f"synchronous={synchronous!r}")
    engine = create_engine(
        url, connect_args={"check_same_thread": False, "timeout": busy_timeout_s}, echo=echo
    )

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: sqlite3.Connection, _record: object) -> None:
        dbapi_connection.isolation_level = None
        cur = dbapi_connection.cursor()
        try:
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA synchronous={synchronous}")
            cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute(f"PRAGMA journal_size_limit={int(journal_size_limit_bytes)}")
            cur.execute(f"PRAGMA wal_autocheckpoint={int(wal_autocheckpoint_pages)}")
            if max_page_count is not None:
                cur.execute(f"PRAGMA max_page_count={int(max_page_count)}")
        finally:
            cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        mode = conn.get_execution_options().get(BEGIN_OPTION, "")
        conn.exec_driver_sql(f"BEGIN {mode}".strip())

    return engine


def writer(engine: Engine) -> Engine:
    """The same engine, whose transactions take SQLite's write lock at BEGIN.

    A deferred transaction that reads first and writes later can fail with SQLITE_BUSY when
    another writer committed in between; BEGIN IMMEDIATE waits (busy_timeout) instead.
    """
    if engine.dialect.name != "sqlite":
        return engine
    return engine.execution_options(**{BEGIN_OPTION: "IMMEDIATE"})


def is_sqlite(engine: Engine) -> bool:
    return engine.dialect.name == "sqlite"


def sqlite_path(engine: Engine) -> Path | None:
    """The database file of a SQLite engine (None for PostgreSQL or in-memory)."""
    if not is_sqlite(engine) or engine.url.database in (None, "", ":memory:"):
        return None
    return Path(engine.url.database)
