"""The store's two kinds of transaction and the counters table, shared by its parts.

A read runs in a short transaction and turns driver errors into the typed ones
(storage.errors); a corrupt file found by a read or a write is set aside once and the call
runs again on the new database (with on_corrupt="recover"). A write that finds the disk full
releases the reserve, checkpoints, evicts and retries. The parts of the store (outbox.py,
space.py, blockstore.py) build on this class; the hooks at the end are theirs.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from sqlalchemy import Connection, Engine, insert, select, update
from sqlalchemy import exc as sa_exc

from gyrogate.log import RepeatLimiter, get_logger
from gyrogate.storage.dialect import CheckpointMode, Dialect, dialect_for
from gyrogate.storage.engine import writer
from gyrogate.storage.errors import (
    DatabaseCorruptError,
    StorageError,
    StorageFullError,
    translate,
)
from gyrogate.storage.models import StoreStats
from gyrogate.storage.schema import TABLES, counters

log = get_logger("gyrogate.storage")

T = TypeVar("T")

# Names in the counters table: what retention evicted, so that seqs never repeat.
BLOCKS_EVICTED = "blocks.evicted_through"
HEADINGS_EVICTED = "headings.evicted_through:"  # + vehicle
HEADINGS_FLOOR = "headings.seq_floor"  # every vehicle's next seq is above it (recovery)


class Transactions:
    """engine: from engine.make_engine. full_retries: evict-and-retry rounds after a
    StorageFullError before giving up. read_only: every write raises StorageError."""

    def __init__(self, engine: Engine, *, full_retries: int, read_only: bool) -> None:
        self.engine = engine
        self.dialect: Dialect = dialect_for(engine, [t.name for t in TABLES])
        self.full_retries = full_retries
        self.read_only = read_only
        self.stats = StoreStats()
        self._w = writer(engine)
        self._lock = threading.RLock()
        self._generation = 0  # new database files started by recovery
        # A full disk fails every write until eviction catches up: one line, then a count.
        self._limiter = RepeatLimiter(log)
        self._full_pending = False

    def _read(self, fn: Callable[[Connection], T], *, recover: bool = True) -> T:
        """fn in a read transaction. A corrupt file: with on_corrupt="recover" (and
        `recover`), it is set aside, a new database started and fn run again there."""
        generation = self._generation
        try:
            with self.engine.connect() as conn:
                return fn(conn)
        except sa_exc.DBAPIError as e:
            typed = translate(e)
            if typed is None:
                raise
            if not (recover and isinstance(typed, DatabaseCorruptError)):
                raise typed from e
            self._recover_once(typed, generation, e)
        with self.engine.connect() as conn:
            return fn(conn)

    def _recover_once(self, typed: StorageError, generation: int, cause: BaseException) -> None:
        """A call that found the file corrupt: recover, unless another thread already did
        since the call began (then the call just runs again, on the new file)."""
        with self._lock:
            if self._generation != generation:
                return
            if not self._can_recover():
                raise typed from cause
            self.recover_from_corruption(str(typed))

    def _write(self, fn: Callable[[Connection], T], what: str, evict_on_full: bool = True) -> T:
        """Run fn in one write transaction; on a full disk, evict and retry."""
        if self.read_only:
            raise StorageError(f"store opened read-only: cannot write ({what})")
        attempt = 0
        recovered = False
        while True:
            generation = self._generation
            try:
                with self._w.begin() as conn:
                    out = fn(conn)
                if self._full_pending:
                    self._full_pending = False
                    self._limiter.resolve("storage.full")
                return out
            except sa_exc.DBAPIError as e:
                typed = translate(e)
                if typed is None:
                    raise
                if isinstance(typed, DatabaseCorruptError) and not recovered:
                    # Once per write: a new database that is corrupt at once is not ours to fix.
                    recovered = True
                    self._recover_once(typed, generation, e)
                    continue
                if not isinstance(typed, StorageFullError):
                    raise typed from e
                self.stats.full_events += 1
                self.stats.last_error = f"storage full: {typed}"
                self.stats.last_error_s = time.time()
                self._full_pending = True
                self._limiter.log(
                    "warning", "storage.full", what=what, attempt=attempt, error=str(typed)
                )
                # The reserve is room held back for this moment: an eviction, too, needs
                # room in the WAL to delete rows.
                if self._release_reserve():
                    continue
                if not evict_on_full or attempt >= self.full_retries:
                    raise typed from e
                # RESTART, not TRUNCATE: the next writer reuses the WAL file from its start,
                # in room the WAL already holds; a truncated WAL would have to grow again into
                # free space that another writer may take first.
                self.checkpoint("RESTART")
                if self._evict_for_space() == 0:
                    raise typed from e
                attempt += 1

    def checkpoint(self, mode: CheckpointMode = "PASSIVE") -> None:
        """Copy the WAL into the main file (SQLite; TRUNCATE also empties the WAL file).
        Skipped, with a debug line, when readers keep it from running now."""
        self.dialect.checkpoint(self.engine, mode)

    # -- the counters table ---------------------------------------------------------------

    @staticmethod
    def _counter(conn: Connection, name: str) -> int | None:
        value: int | None = conn.execute(
            select(counters.c.value).where(counters.c.name == name)
        ).scalar()
        return value

    @staticmethod
    def _set_counter(conn: Connection, name: str, value: int) -> None:
        done = conn.execute(
            update(counters).where(counters.c.name == name).values(value=value)
        ).rowcount
        if not done:
            conn.execute(insert(counters).values(name=name, value=value))

    # -- hooks of the parts above ---------------------------------------------------------

    def _release_reserve(self) -> bool:
        """Free the room held back for a full disk; True when there was some (space.py)."""
        raise NotImplementedError

    def _evict_for_space(self) -> int:
        """After a full disk: evict something; how many rows (space.py)."""
        raise NotImplementedError

    def _can_recover(self) -> bool:
        """Whether a corrupt file may be set aside now (blockstore.py)."""
        raise NotImplementedError

    def recover_from_corruption(self, reason: str) -> dict[str, Any]:
        """Set the corrupt file aside and go on in a new one (blockstore.py)."""
        raise NotImplementedError
