"""Typed storage errors, and the translation of driver errors into them.

Callers (the daemon's storage thread, export, replay) handle these few types instead of
matching driver messages: a full card is not a corrupt card, and neither is a bug.
"""

from __future__ import annotations

import sqlite3

from sqlalchemy import exc as sa_exc

from gyrogate.errors import GyrogateError

SQLITE_BUSY = 5
SQLITE_LOCKED = 6
SQLITE_CORRUPT = 11
SQLITE_FULL = 13
SQLITE_NOTADB = 26
PG_DISK_FULL = "53100"


class StorageError(GyrogateError):
    """Base of every error the storage layer raises on purpose."""


class StorageFullError(StorageError):
    """The database or the disk is full (SQLITE_FULL, PostgreSQL 53100 disk_full)."""


class DatabaseCorruptError(StorageError):
    """SQLite reports a malformed database file (SQLITE_CORRUPT, SQLITE_NOTADB)."""


class DatabaseBusyError(StorageError):
    """Another connection held the database's lock past the busy timeout (SQLITE_BUSY,
    SQLITE_LOCKED): the write did not happen and may be tried again."""


class CorruptBlockError(StorageError):
    """A stored block whose checksum or shape does not match: its data must not be used."""

    def __init__(self, seq: int, reason: str) -> None:
        super().__init__(f"block seq={seq} is corrupt: {reason}")
        self.seq = seq
        self.reason = reason


class SchemaTooNewError(StorageError):
    """The database was written by a newer gyrogate than this one (unknown schema version)."""


def translate(error: BaseException) -> StorageError | None:
    """The typed error for a driver error, or None when it is none of ours."""
    orig = error.orig if isinstance(error, sa_exc.DBAPIError) else error
    if isinstance(orig, sqlite3.Error):
        code = getattr(orig, "sqlite_errorcode", None)
        primary = code & 0xFF if isinstance(code, int) else None
        text = str(orig)
        if primary == SQLITE_FULL or "database or disk is full" in text:
            return StorageFullError(text)
        if primary in (SQLITE_CORRUPT, SQLITE_NOTADB) or "malformed" in text:
            return DatabaseCorruptError(text)
        if primary in (SQLITE_BUSY, SQLITE_LOCKED) or "database is locked" in text:
            return DatabaseBusyError(text)
        return None
    if getattr(orig, "sqlstate", None) == PG_DISK_FULL:
        return StorageFullError(str(orig))
    if isinstance(orig, OSError) and orig.errno == 28:  # ENOSPC outside the driver
        return StorageFullError(str(orig))
    return None
