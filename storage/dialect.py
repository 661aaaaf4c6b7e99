"""What differs between the two databases a BlockStore runs on, as one strategy object each.

SQLite (the car) is a file on a filesystem the store shares with other files: it has a WAL
to checkpoint, a writer lock beside it, a reserve file, free space to watch, and a file that
can be set aside when corrupt. PostgreSQL (the fleet side, tests) is a server: none of that
applies, its size is the relations' size, and space freed by a delete is reused only after
VACUUM. The store asks its dialect instead of testing which database it has.
"""

from __future__ import annotations

import fcntl
import os
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal, Protocol

from sqlalchemy import Connection, Engine, text

from gyrogate.log import get_logger
from gyrogate.storage.engine import is_sqlite, sqlite_path
from gyrogate.storage.errors import StorageError, translate
from gyrogate.storage.models import StorageSize

log = get_logger("gyrogate.storage")

CheckpointMode = Literal["PASSIVE", "FULL", "RESTART", "TRUNCATE"]
# How the store runs a query in a read transaction (its own typed-error handling around it).
Reader = Callable[[Callable[[Connection], int]], int]


class Dialect(Protocol):
    """What the store needs to know of its database beyond SQL."""

    @property
    def file(self) -> Path | None:
        """The database file (SQLite), None for a server."""
        ...

    @property
    def eviction_rounds(self) -> int:
        """Evict-and-measure rounds a retention pass may take (the size must be able to
        drop in between)."""
        ...

    def size(self, engine: Engine, read: Reader) -> StorageSize: ...

    def wal_cap_bytes(self, engine: Engine) -> int:
        """The WAL's checkpoint threshold in bytes (0: no WAL to leave room for)."""
        ...

    def filesystem(self) -> tuple[int, int] | None:
        """(size, bytes available) of the filesystem the database is on; None when it is
        not on one of ours, or it cannot be read."""
        ...

    def checkpoint(self, engine: Engine, mode: CheckpointMode) -> None: ...

    def integrity_check(self, engine: Engine) -> str: ...

    def quick_check(self, engine: Engine, timeout_s: float) -> str: ...

    def lock_writer(self) -> None:
        """Take the one-writer lock (raises StorageError when another writer holds it)."""
        ...

    def unlock_writer(self) -> None: ...


class SqliteDialect:
    """A SQLite file in WAL mode."""

    eviction_rounds = 8

    def __init__(self, path: Path) -> None:
        self._path = path
        self._lock_fd: int | None = None

    @property
    def file(self) -> Path:
        return self._path

    def sibling(self, suffix: str) -> Path:
        """A file beside the database: "-wal", "-lock", "-reserve"."""
        return self._path.with_name(self._path.name + suffix)

    def pragmas(self, engine: Engine, *names: str) -> list[int]:
        raw = engine.raw_connection()
        try:
            cur = raw.cursor()
            out = []
            for name in names:
                cur.execute(f"PRAGMA {name}")
                row = cur.fetchone()
                if row is None:
                    raise StorageError(f"PRAGMA {name} gave no value")
                out.append(int(row[0]))
            cur.close()
            return out
        except Exception as e:  # re-raised, typed when it is one of ours
            typed = translate(e)
            if typed is None:
                raise
            raise typed from e
        finally:
            raw.close()

    def size(self, engine: Engine, read: Reader) -> StorageSize:
        page_size, page_count, free_count = self.pragmas(
            engine, "page_size", "page_count", "freelist_count"
        )
        try:
            wal_bytes = self.sibling("-wal").stat().st_size
        except FileNotFoundError:
            wal_bytes = 0
        return StorageSize(page_size * page_count, wal_bytes, page_size * free_count)

    def wal_cap_bytes(self, engine: Engine) -> int:
        pages, page_size = self.pragmas(engine, "wal_autocheckpoint", "page_size")
        return pages * page_size

    def filesystem(self) -> tuple[int, int] | None:
        try:
            fs = os.statvfs(self._path.parent)
        except OSError:
            return None
        return fs.f_blocks * fs.f_frsize, fs.f_bavail * fs.f_frsize

    def checkpoint(self, engine: Engine, mode: CheckpointMode) -> None:
        raw = engine.raw_connection()
        try:
            cur = raw.cursor()
            cur.execute(f"PRAGMA wal_checkpoint({mode})")
            cur.fetchall()
            cur.close()
        except sqlite3.Error as e:  # busy, locked: a checkpoint not run now runs at the next commit
            log.debug("storage.checkpoint_skipped", mode=mode, error=str(e))
        finally:
            raw.close()

    def integrity_check(self, engine: Engine) -> str:
        raw = engine.raw_connection()
        try:
            cur = raw.cursor()
            cur.execute("PRAGMA integrity_check")
            return "\n".join(str(r[0]) for r in cur.fetchall())
        finally:
            raw.close()

    def quick_check(self, engine: Engine, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        raw = engine.raw_connection()
        try:
            dbapi = raw.driver_connection
            if not isinstance(dbapi, sqlite3.Connection):
                raise TypeError(f"expected a sqlite3 connection, got {type(dbapi).__name__}")
            dbapi.set_progress_handler(lambda: int(time.monotonic() > deadline), 10000)
            try:
                cur = raw.cursor()
                cur.execute("PRAGMA quick_check")
                return "\n".join(str(r[0]) for r in cur.fetchall())
            except sqlite3.OperationalError as e:
                if time.monotonic() > deadline and "interrupt" in str(e):
                    return "not finished"
                raise
            except sqlite3.DatabaseError as e:
                # A check that cannot even read the file has found what it looks for.
                return f"unreadable: {e}"
            finally:
                dbapi.set_progress_handler(None, 0)
        finally:
            raw.close()

    def lock_writer(self) -> None:
        # One writer per database: the in-memory seq counters assume it. The kernel drops
        # the lock when the process dies, kill -9 included.
        path = self.sibling("-lock")
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise StorageError(f"{self._path} is already open for writing (lock {path})") from None
        self._lock_fd = fd

    def unlock_writer(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None


class PostgresDialect:
    """A PostgreSQL schema: no file, no WAL of ours, no writer lock (the seq counters still
    assume one writer per vehicle)."""

    # PostgreSQL reuses the space of deleted rows only after VACUUM, so its size does not
    # drop at once: one round, sized from the excess, is all that can be judged there.
    eviction_rounds = 1

    def __init__(self, table_names: list[str]) -> None:
        self._table_names = table_names

    @property
    def file(self) -> None:
        return None

    def size(self, engine: Engine, read: Reader) -> StorageSize:
        names = self._table_names

        def q(conn: Connection) -> int:
            return int(
                conn.execute(
                    text(
                        "SELECT COALESCE(SUM(pg_total_relation_size(c.oid)), 0)"
                        " FROM pg_class c JOIN pg_namespace n ON n.oid = c.relnamespace"
                        " WHERE n.nspname = current_schema() AND c.relkind = 'r'"
                        " AND c.relname = ANY(:names)"
                    ),
                    {"names": names},
                ).scalar_one()
            )

        return StorageSize(read(q), 0, 0)

    def wal_cap_bytes(self, engine: Engine) -> int:
        return 0

    def filesystem(self) -> None:
        return None

    def checkpoint(self, engine: Engine, mode: CheckpointMode) -> None:
        return None

    def integrity_check(self, engine: Engine) -> str:
        return "ok"

    def quick_check(self, engine: Engine, timeout_s: float) -> str:
        return "ok"

    def lock_writer(self) -> None:
        return None

    def unlock_writer(self) -> None:
        return None


def dialect_for(engine: Engine, table_names: list[str]) -> SqliteDialect | PostgresDialect:
    """The dialect of an engine from engine.make_engine."""
    if not is_sqlite(engine):
        return PostgresDialect(table_names)
    path = sqlite_path(engine)
    if path is None:
        raise ValueError("a BlockStore on SQLite needs a database file, not :memory:")
    return SqliteDialect(path)
