"""BlockStore: the recording database of one gateway (raw blocks, fixes, heading records,
the uplink outbox) with bounded size.

A synchronous API: the daemon calls it from one storage thread, off the event loop. Every
write is one transaction; a block is durable when append_block returns (see engine.py for
what synchronous=FULL and NORMAL promise). Sequence numbers (block seq, heading seq per
vehicle) continue after a restart and after retention removed the rows that held them.

Retention keeps StorageSize.used_bytes (live pages of the main file plus the WAL) under
`max_bytes`, and under what the filesystem still has room for (budget_bytes): when it is
exceeded, the oldest raw blocks are evicted down to `low_water` of the bound; only when no
block is left are heading records that the server acknowledged, and GPS fixes, evicted,
oldest first. Records still in the outbox (parked ones included) are never evicted. Each
eviction is one log line (event storage.evicted). A full disk or page budget
(StorageFullError) during a write releases the reserve file, checkpoints, evicts a slice of
the oldest blocks and retries; the error reaches the caller only when nothing more can be
evicted. storage/README.md has the figures behind these choices.
"""

from __future__ import annotations

import fcntl
import math
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Literal, TypeVar

import numpy as np
from sqlalchemy import (
    Connection,
    Engine,
    and_,
    delete,
    func,
    insert,
    select,
    text,
    tuple_,
    update,
)
from sqlalchemy import exc as sa_exc

from gyrogate.floats import none_if_nan
from gyrogate.log import RepeatLimiter, get_logger
from gyrogate.records import GpsFix, HeadingRecord
from gyrogate.storage import recovery
from gyrogate.storage.blockcodec import decode_block, encode_block
from gyrogate.storage.engine import Synchronous, is_sqlite, make_engine, sqlite_path, writer
from gyrogate.storage.errors import (
    CorruptBlockError,
    DatabaseCorruptError,
    SchemaTooNewError,
    StorageError,
    StorageFullError,
    translate,
)
from gyrogate.storage.migrations import HEAD, current_version, migrate
from gyrogate.storage.models import Block, ImuConfig, OutboxEntry, StorageSize, StoreStats
from gyrogate.storage.schema import TABLES, blocks, config_snapshots, counters, fixes, headings
from gyrogate.storage.schema import outbox as outbox_t

log = get_logger("gyrogate.storage")

T = TypeVar("T")
RecordKey = tuple[str, int]

_BLOCKS_EVICTED = "blocks.evicted_through"
_HEADINGS_EVICTED = "headings.evicted_through:"
_HEADINGS_FLOOR = "headings.seq_floor"  # every vehicle's next seq is above it (recovery)
_MAX_RECOVERIES = 5  # corrupt files set aside by one store
_RECOVERY_INTERVAL_S = 60.0
_ROW_OVERHEAD_BYTES = 64  # record header, cell pointer and page slack per block row


def wal_pages_for(max_bytes: int | None) -> int:
    """WAL checkpoint threshold, in pages: SQLite's default of 1000 (4 MiB), but at most
    about 5 % of the bound (retention or filesystem size), so that the WAL cannot crowd out
    the recording."""
    if max_bytes is None:
        return 1000
    return max(8, min(1000, max_bytes // 4096 // 20))


def _bound_for_wal(target: str | os.PathLike, max_bytes: int | None) -> int | None:
    """The smaller of max_bytes and the size of the filesystem a SQLite file goes on."""
    text = os.fspath(target)
    if "://" in text and not text.startswith("sqlite"):
        return max_bytes
    path = text.split(":///", 1)[-1] if "://" in text else text
    try:
        fs = os.statvfs(os.path.dirname(os.path.abspath(path)) or ".")
    except OSError:
        return max_bytes
    fs_bytes = fs.f_blocks * fs.f_frsize
    return fs_bytes if max_bytes is None else min(max_bytes, fs_bytes)


def _none_to_nan(x: float | None) -> float:
    return float("nan") if x is None else float(x)


class BlockStore:
    """The store over an engine (engine.make_engine); use BlockStore.open for a path or URL.

    max_bytes: retention bound on StorageSize.used_bytes, bytes (None: unbounded).
    low_water: eviction goes down to this fraction of max_bytes, default 0.9, so that it runs
        rarely and in batches.
    retention_check_every: blocks between size checks, default 8 (a check costs a few
        PRAGMA reads and two stat calls).
    full_retries: evict-and-retry rounds after a StorageFullError before giving up, default 3.
    min_free_bytes: SQLite only: room to leave free on the filesystem, bytes (default: twice
        the WAL checkpoint threshold, at most a tenth of the filesystem). The database grows
        only into the space above it, so on a filling card old blocks are evicted while a
        checkpoint and an eviction still have room to run, not after a write failed.
    read_only: never write (export, status while the daemon records): no migration, no
        retention; writes raise StorageError. The schema must be current already.
    """

    def __init__(
        self,
        engine: Engine,
        *,
        max_bytes: int | None = None,
        low_water: float = 0.9,
        retention_check_every: int = 8,
        full_retries: int = 3,
        min_free_bytes: int | None = None,
        read_only: bool = False,
    ) -> None:
        if max_bytes is not None and max_bytes <= 0:
            raise ValueError(f"max_bytes={max_bytes} must be positive")
        if not 0.0 < low_water <= 1.0:
            raise ValueError(f"low_water={low_water} must be in (0, 1]")
        self.engine = engine
        self.max_bytes = max_bytes
        self.low_water = low_water
        self.retention_check_every = max(1, retention_check_every)
        self.full_retries = full_retries
        self.stats = StoreStats()
        self._w = writer(engine)
        self._lock = threading.RLock()
        self._path = sqlite_path(engine)
        self._heading_next: dict[str, int] = {}
        self._config_id: int | None = None
        self._config: ImuConfig | None = None
        self.on_corrupt: Literal["raise", "recover"] = "raise"
        self._engine_factory: Callable[[], Engine] | None = None
        self._generation = 0  # new database files started by recovery
        self._since_check = 0
        self._block_bytes = 40 * 32
        self._corrupt_seen: set[int] = set()
        self._over_budget_logged = False
        # A full disk fails every write until eviction catches up: one line, then a count.
        self._limiter = RepeatLimiter(log)
        self._full_pending = False
        self._keep_free: dict[str, int] = {}
        self.read_only = read_only
        self._lock_fd: int | None = None
        if self._path is not None and not read_only:
            self._take_writer_lock()
        try:
            self._read(lambda conn: None)  # fail here, typed, on an unreadable file
            if read_only:
                version = self._read(current_version)
                if version != HEAD:
                    raise (SchemaTooNewError if version > HEAD else StorageError)(
                        f"database schema version {version}, this gyrogate reads {HEAD}"
                        + ("" if version > HEAD else ": open it once read-write to upgrade it")
                    )
            else:
                try:
                    migrate(engine)
                except sa_exc.DBAPIError as e:  # a corrupt schema page: typed, like a read
                    typed = translate(e)
                    if typed is None:
                        raise
                    raise typed from e
            self._next_seq = self._load_next_block_seq()
            self._wal_cap_bytes = 0
            if self._path is not None:
                pages, page_size = self._pragmas("wal_autocheckpoint", "page_size")
                self._wal_cap_bytes = pages * page_size
            if min_free_bytes is None and self._path is not None:
                try:
                    fs = os.statvfs(self._path.parent)
                    fs_bytes = fs.f_blocks * fs.f_frsize
                except OSError:
                    fs_bytes = 0
                min_free_bytes = min(2 * self._wal_cap_bytes, fs_bytes // 10)
            self.min_free_bytes = max(0, min_free_bytes or 0)
            # A file of our own that holds back room for a checkpoint and an eviction, released
            # when the filesystem is full (another process may have taken the last byte).
            self._reserve_path: Path | None = None
            self.reserve_bytes = 0
            if self._path is not None and self.min_free_bytes:
                self._reserve_path = self._path.with_name(self._path.name + "-reserve")
                self.reserve_bytes = min(self._wal_cap_bytes + 65536, self.min_free_bytes)
                if not read_only:
                    self._ensure_reserve()
        except BaseException:
            self._release_writer_lock()
            raise

    def _take_writer_lock(self) -> None:
        # One writer per database: the in-memory seq counters assume it. The kernel drops
        # the lock when the process dies, kill -9 included.
        path = self._path.with_name(self._path.name + "-lock")
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise StorageError(f"{self._path} is already open for writing (lock {path})") from None
        self._lock_fd = fd

    def _release_writer_lock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    @classmethod
    def open(
        cls,
        target: str | os.PathLike,
        *,
        max_bytes: int | None = None,
        synchronous: Synchronous = "FULL",
        max_page_count: int | None = None,
        pg_schema: str | None = None,
        on_corrupt: Literal["raise", "recover"] = "raise",
        quick_check_s: float = 10.0,
        **kwargs,
    ) -> BlockStore:
        """Open (creating or upgrading) the database at a SQLite path or database URL.

        synchronous, max_page_count, pg_schema: see engine.make_engine.
        on_corrupt: "raise" (default): a corrupt SQLite file raises DatabaseCorruptError.
            "recover" (the daemon): a file that is no database, fails PRAGMA quick_check
            at open (at most quick_check_s), or turns out corrupt later, is set aside and a
            new database started (recover_from_corruption).
        Other keyword arguments go to BlockStore().
        """
        wal_pages = wal_pages_for(_bound_for_wal(target, max_bytes))

        def make() -> Engine:
            return make_engine(
                target,
                synchronous=synchronous,
                max_page_count=max_page_count,
                pg_schema=pg_schema,
                wal_autocheckpoint_pages=wal_pages,
                journal_size_limit_bytes=wal_pages * 4096,
            )

        engine = make()
        path = sqlite_path(engine)
        recover = on_corrupt == "recover" and path is not None and not kwargs.get("read_only")
        reason = None
        try:
            if pg_schema is not None and not kwargs.get("read_only"):
                with engine.begin() as conn:
                    conn.execute(text(f"CREATE SCHEMA IF NOT EXISTS {pg_schema}"))
            store = cls(engine, max_bytes=max_bytes, **kwargs)
        except DatabaseCorruptError as e:
            engine.dispose()
            if not recover:
                raise
            reason = f"at open: {e}"
            aside = recovery.set_aside(path)
            engine = make()
            try:
                store = cls(engine, max_bytes=max_bytes, **kwargs)
                store._adopt(recovery.salvage(aside), reason, aside)
            except BaseException:
                engine.dispose()
                raise
        except BaseException:
            engine.dispose()
            raise
        store._engine_factory = make
        store.on_corrupt = on_corrupt
        if recover and reason is None:
            verdict = store.quick_check(quick_check_s)
            if verdict not in ("ok", "not finished"):
                store.recover_from_corruption(f"quick_check at open: {verdict[:500]}")
            elif verdict != "ok":
                log.warning("storage.quick_check_unfinished", timeout_s=quick_check_s)
        return store

    def close(self) -> None:
        """Checkpoint the WAL into the main file (SQLite) and close every connection."""
        with self._lock:
            if self._path is not None and not self.read_only:
                self.checkpoint("TRUNCATE")
            self.engine.dispose()
            self._release_writer_lock()

    def __enter__(self) -> BlockStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- transactions ---------------------------------------------------------------------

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

    # -- sequence numbers -----------------------------------------------------------------

    @staticmethod
    def _counter(conn: Connection, name: str) -> int | None:
        return conn.execute(select(counters.c.value).where(counters.c.name == name)).scalar()

    @staticmethod
    def _set_counter(conn: Connection, name: str, value: int) -> None:
        done = conn.execute(
            update(counters).where(counters.c.name == name).values(value=value)
        ).rowcount
        if not done:
            conn.execute(insert(counters).values(name=name, value=value))

    def _load_next_block_seq(self) -> int:
        def q(conn: Connection) -> int:
            top = conn.execute(select(func.max(blocks.c.seq))).scalar()
            evicted = self._counter(conn, _BLOCKS_EVICTED)
            return max(top or 0, evicted or 0) + 1

        return self._read(q)

    @property
    def next_block_seq(self) -> int:
        """The seq the next append_block will get (1 for an empty new database)."""
        return self._next_seq

    def next_heading_seq(self, vehicle: str) -> int:
        """The seq the next heading record of `vehicle` will get."""
        with self._lock:
            if vehicle not in self._heading_next:

                def q(conn: Connection) -> int:
                    top = conn.execute(
                        select(func.max(headings.c.seq)).where(headings.c.vehicle == vehicle)
                    ).scalar()
                    evicted = self._counter(conn, _HEADINGS_EVICTED + vehicle)
                    floor = self._counter(conn, _HEADINGS_FLOOR)
                    return max(top or 0, evicted or 0, floor or 0) + 1

                self._heading_next[vehicle] = self._read(q)
            return self._heading_next[vehicle]

    # -- configuration snapshots ----------------------------------------------------------

    def set_config(self, config: ImuConfig) -> int:
        """Record `config` (once per distinct value) and tag the following blocks with it."""
        digest = config.digest()

        def fn(conn: Connection) -> int:
            found = conn.execute(
                select(config_snapshots.c.id).where(config_snapshots.c.digest == digest)
            ).scalar()
            if found is not None:
                return int(found)
            return int(
                conn.execute(
                    insert(config_snapshots)
                    .values(
                        digest=digest,
                        created_s=time.time(),
                        rate_hz=config.rate_hz,
                        sample_rate_hz=config.sample_rate_hz,
                        gyro_range_dps=config.gyro_range_dps,
                        filter_taps=config.filter_taps,
                        mounting=",".join(config.mounting),
                    )
                    .returning(config_snapshots.c.id)
                ).scalar_one()
            )

        with self._lock:
            self._config_id = self._write(fn, "config")
            self._config = config
            return self._config_id

    def config(self, config_id: int) -> ImuConfig:
        row = self._read(
            lambda conn: conn.execute(
                select(config_snapshots).where(config_snapshots.c.id == config_id)
            ).one()
        )
        return ImuConfig(
            row.rate_hz,
            row.sample_rate_hz,
            row.gyro_range_dps,
            row.filter_taps,
            tuple(row.mounting.split(",")),
        )

    # -- blocks ---------------------------------------------------------------------------

    def append_block(self, words: np.ndarray, t_s: np.ndarray) -> int:
        """Store one block in one transaction and return its seq; durable on return.

        words: (N, 12) uint16 raw burst words; t_s: (N,) UTC Unix seconds (float64).
        Raises ValueError/TypeError on a malformed block, StorageFullError when even after
        eviction nothing fits.
        """
        enc = encode_block(words, t_s)
        with self._lock:
            seq = self._next_seq
            row = {
                "seq": seq,
                "t_first_s": enc.t_first_s,
                "t_last_s": enc.t_last_s,
                "n_frames": enc.n_frames,
                "words": enc.words,
                "t_s": enc.t_s,
                "crc32": enc.crc32,
            }
            # The config id is read inside: after a recovery it is the new database's.
            self._write(
                lambda conn: conn.execute(insert(blocks), {**row, "config_id": self._config_id}),
                "block",
            )
            self._next_seq = seq + 1
            self._block_bytes = len(enc.words) + len(enc.t_s)
            self.stats.blocks_written += 1
            self._since_check += 1
            if self._since_check >= self.retention_check_every and (
                self.max_bytes is not None or self._path is not None
            ):
                self._since_check = 0
                try:
                    self.enforce_retention()
                except StorageError as e:
                    # The block is committed; retention will run again at the next check.
                    self.stats.last_error = f"retention: {e}"
                    self.stats.last_error_s = time.time()
                    self._limiter.log("warning", "storage.retention_failed", error=str(e))
        return seq

    def iter_blocks(
        self,
        start_seq: int | None = None,
        stop_seq: int | None = None,
        *,
        t_start_s: float | None = None,
        t_stop_s: float | None = None,
        batch: int = 256,
        on_corrupt: Literal["skip", "raise"] = "skip",
    ) -> Iterator[Block]:
        """Blocks in seq order, each checked against its checksum and header.

        start_seq <= seq < stop_seq; t_start_s/t_stop_s keep blocks that overlap
        [t_start_s, t_stop_s). Reads `batch` rows per short read transaction, so a long
        export does not hold back WAL checkpoints. A corrupt block is logged
        (storage.corrupt_block), counted in stats, and skipped, or raised as
        CorruptBlockError with on_corrupt="raise"; it is never returned.
        """
        for r, w, t, reason in self._rows(start_seq, stop_seq, t_start_s, t_stop_s, batch):
            if reason is not None:
                if on_corrupt == "raise":
                    raise CorruptBlockError(r.seq, reason)
                continue
            yield Block(r.seq, r.t_first_s, r.t_last_s, w, t, r.config_id)

    def _rows(self, start_seq, stop_seq, t_start_s, t_stop_s, batch):
        """(row, words, t_s, None) for sound rows, (row, None, None, reason) for corrupt ones
        (each reported once per store)."""
        conds = []
        if stop_seq is not None:
            conds.append(blocks.c.seq < stop_seq)
        if t_start_s is not None:
            conds.append(blocks.c.t_last_s >= t_start_s)
        if t_stop_s is not None:
            conds.append(blocks.c.t_first_s < t_stop_s)
        start_after = (start_seq if start_seq is not None else 0) - 1
        for r in self._scan(blocks, blocks.c.seq, conds, start_after, batch):
            try:
                w, t = decode_block(r.words, r.t_s, r.n_frames, r.crc32)
                if t[0] != r.t_first_s or t[-1] != r.t_last_s:
                    raise ValueError("t_first_s/t_last_s do not match the time blob")
            except ValueError as e:
                self._report_corrupt(r.seq, str(e))
                yield r, None, None, str(e)
                continue
            yield r, w, t, None

    def _scan(self, table, key, conds: list, start_after: int, batch: int) -> Iterator:
        """Rows of `table` in `key` order after start_after, `batch` per read transaction;
        past a page of the file that cannot be read, key by key (recovery.scan_rows): every
        readable row is returned, the unreadable keys are logged and listed in
        stats.unreadable."""

        def fetch_batch(after: int, n: int) -> list:
            q = select(table).where(and_(key > after, *conds)).order_by(key).limit(n)
            return self._read(lambda conn: conn.execute(q).all(), recover=False)

        def fetch_one(k: int):
            q = select(table).where(and_(key == k, *conds))
            return self._read(lambda conn: conn.execute(q).first(), recover=False)

        def top_key() -> int | None:
            return self._read(
                lambda conn: conn.execute(select(func.max(key))).scalar(), recover=False
            )

        def unreadable(first: int, last: int) -> None:
            what = f"{table.name} {key.name} {first}-{last}"
            self.stats.unreadable.append(what)
            log.error("storage.unreadable_rows", table=table.name, first=first, last=last)

        yield from recovery.scan_rows(
            fetch_batch,
            fetch_one,
            lambda r: getattr(r, key.name),
            top_key,
            unreadable,
            start_after=start_after,
            batch=batch,
            corrupt=DatabaseCorruptError,
        )

    def _report_corrupt(self, seq: int, reason: str) -> None:
        if seq in self._corrupt_seen:
            return
        self._corrupt_seen.add(seq)
        self.stats.corrupt_blocks += 1
        self.stats.corrupt_seqs.append(seq)
        log.error("storage.corrupt_block", seq=seq, reason=reason)

    def verify_blocks(self) -> list[int]:
        """The seqs of every stored block that fails its checksum (empty: all intact)."""
        return [r.seq for r, *_, reason in self._rows(None, None, None, None, 256) if reason]

    def block_count(self) -> int:
        return int(
            self._read(lambda c: c.execute(select(func.count()).select_from(blocks)).scalar())
        )

    def block_seq_range(self) -> tuple[int, int] | None:
        """(oldest, newest) stored block seq, None when there is none."""
        lo, hi = self._read(
            lambda c: c.execute(select(func.min(blocks.c.seq), func.max(blocks.c.seq))).one()
        )
        return None if lo is None else (int(lo), int(hi))

    # -- fixes ----------------------------------------------------------------------------

    def add_fixes(self, items: Iterable[GpsFix]) -> int:
        """Store GPS fixes in one transaction; returns how many."""
        rows = [
            {
                "t_s": float(f.t_unix_s),
                "lat_deg": none_if_nan(f.lat_deg),
                "lon_deg": none_if_nan(f.lon_deg),
                "alt_m": none_if_nan(f.alt_m),
                "speed_mps": none_if_nan(f.speed_mps),
                "course_deg": none_if_nan(f.course_deg),
                "valid": bool(f.valid),
                "hdop": none_if_nan(f.hdop),
                "sats": int(f.num_sats),
            }
            for f in items
        ]
        if not rows:
            return 0
        with self._lock:
            self._write(lambda conn: conn.execute(insert(fixes), rows), "fixes")
        return len(rows)

    def fixes(self, t_start_s: float | None = None, t_stop_s: float | None = None) -> list[GpsFix]:
        """Fixes with t_start_s <= t < t_stop_s, in time order."""
        q = select(fixes)
        if t_start_s is not None:
            q = q.where(fixes.c.t_s >= t_start_s)
        if t_stop_s is not None:
            q = q.where(fixes.c.t_s < t_stop_s)
        try:
            rows = self._read(
                lambda c: c.execute(q.order_by(fixes.c.t_s, fixes.c.id)).all(), recover=False
            )
        except DatabaseCorruptError:
            # The time index or a page of the table is unreadable: every row that can be
            # read, through the table itself.
            conds = []
            if t_start_s is not None:
                conds.append(fixes.c.t_s >= t_start_s)
            if t_stop_s is not None:
                conds.append(fixes.c.t_s < t_stop_s)
            rows = sorted(
                self._scan(fixes, fixes.c.id, conds, 0, 1024), key=lambda r: (r.t_s, r.id)
            )
        return [
            GpsFix(
                r.t_s,
                _none_to_nan(r.lat_deg),
                _none_to_nan(r.lon_deg),
                _none_to_nan(r.alt_m),
                _none_to_nan(r.speed_mps),
                _none_to_nan(r.course_deg),
                bool(r.valid),
                _none_to_nan(r.hdop),
                int(r.sats),
            )
            for r in rows
        ]

    # -- heading records and the outbox ---------------------------------------------------

    def add_heading_record(self, record: HeadingRecord) -> HeadingRecord:
        """Assign the next seq of record.vehicle, store the record and enqueue it in the
        outbox, in one transaction. Returns the record with its seq."""
        with self._lock:
            seq = self.next_heading_seq(record.vehicle)
            bx, by, bz = record.gyro_bias_dps
            row = {
                "vehicle": record.vehicle,
                "seq": seq,
                "v": record.v,
                "t_s": float(record.t_unix_s),
                "lat_deg": none_if_nan(record.lat_deg),
                "lon_deg": none_if_nan(record.lon_deg),
                "speed_mps": none_if_nan(record.speed_mps),
                "cog_deg": none_if_nan(record.cog_deg),
                "heading_deg": none_if_nan(record.heading_deg),
                "heading_sigma_deg": none_if_nan(record.heading_sigma_deg),
                "pitch_deg": none_if_nan(record.pitch_deg),
                "roll_deg": none_if_nan(record.roll_deg),
                "bias_x_dps": none_if_nan(bx),
                "bias_y_dps": none_if_nan(by),
                "bias_z_dps": none_if_nan(bz),
                "mag_ok": bool(record.mag_ok),
                "gps_ok": bool(record.gps_ok),
                "method": record.method,
            }
            queued = {
                "vehicle": record.vehicle,
                "seq": seq,
                "enqueued_s": time.time(),
                "attempts": 0,
                "parked": False,
            }

            def fn(conn: Connection) -> None:
                conn.execute(insert(headings), row)
                conn.execute(insert(outbox_t), queued)

            self._write(fn, "heading")
            self._heading_next[record.vehicle] = seq + 1
        return replace(record, seq=seq)

    @staticmethod
    def _record_from_row(r) -> HeadingRecord:
        return HeadingRecord(
            vehicle=r.vehicle,
            seq=int(r.seq),
            v=int(r.v),
            t_unix_s=float(r.t_s),
            lat_deg=_none_to_nan(r.lat_deg),
            lon_deg=_none_to_nan(r.lon_deg),
            speed_mps=_none_to_nan(r.speed_mps),
            cog_deg=_none_to_nan(r.cog_deg),
            heading_deg=_none_to_nan(r.heading_deg),
            heading_sigma_deg=_none_to_nan(r.heading_sigma_deg),
            pitch_deg=_none_to_nan(r.pitch_deg),
            roll_deg=_none_to_nan(r.roll_deg),
            gyro_bias_dps=(
                _none_to_nan(r.bias_x_dps),
                _none_to_nan(r.bias_y_dps),
                _none_to_nan(r.bias_z_dps),
            ),
            mag_ok=bool(r.mag_ok),
            gps_ok=bool(r.gps_ok),
            method=r.method,
        )

    def heading_records(
        self, vehicle: str | None = None, start_seq: int | None = None, limit: int | None = None
    ) -> list[HeadingRecord]:
        """Stored heading records (sent or not), by vehicle and seq."""
        q = select(headings)
        if vehicle is not None:
            q = q.where(headings.c.vehicle == vehicle)
        if start_seq is not None:
            q = q.where(headings.c.seq >= start_seq)
        q = q.order_by(headings.c.vehicle, headings.c.seq).limit(limit)
        return [self._record_from_row(r) for r in self._read(lambda c: c.execute(q).all())]

    def outbox_peek(self, limit: int = 100, *, include_parked: bool = False) -> list[OutboxEntry]:
        """The oldest `limit` records waiting for the uplink (by vehicle, seq); nothing is
        removed: delete them with outbox_ack once the server acknowledged them."""
        j = outbox_t.join(
            headings,
            and_(outbox_t.c.vehicle == headings.c.vehicle, outbox_t.c.seq == headings.c.seq),
        )
        q = select(
            headings,
            outbox_t.c.enqueued_s,
            outbox_t.c.attempts,
            outbox_t.c.parked,
            outbox_t.c.last_attempt_s,
            outbox_t.c.last_error,
        ).select_from(j)
        if not include_parked:
            q = q.where(outbox_t.c.parked.is_(False))
        q = q.order_by(outbox_t.c.vehicle, outbox_t.c.seq).limit(limit)
        return [
            OutboxEntry(
                self._record_from_row(r),
                float(r.enqueued_s),
                int(r.attempts),
                bool(r.parked),
                r.last_attempt_s,
                r.last_error,
            )
            for r in self._read(lambda c: c.execute(q).all())
        ]

    @staticmethod
    def _keys(keys: Iterable[RecordKey | HeadingRecord | OutboxEntry]) -> list[RecordKey]:
        out = []
        for k in keys:
            if isinstance(k, HeadingRecord | OutboxEntry):
                k = k.key
            out.append((str(k[0]), int(k[1])))
        return out

    def _outbox_where(self, keys: list[RecordKey]):
        return tuple_(outbox_t.c.vehicle, outbox_t.c.seq).in_(keys)

    def outbox_ack(self, keys: Iterable[RecordKey | HeadingRecord | OutboxEntry]) -> int:
        """Delete acknowledged records from the outbox; returns how many were there."""
        ks = self._keys(keys)
        if not ks:
            return 0
        with self._lock:
            return self._write(
                lambda c: c.execute(delete(outbox_t).where(self._outbox_where(ks))).rowcount,
                "ack",
                evict_on_full=False,
            )

    def outbox_attempted(
        self, keys: Iterable[RecordKey | HeadingRecord | OutboxEntry], error: str | None = None
    ) -> int:
        """Count one delivery attempt (and its error, if any) for these records."""
        ks = self._keys(keys)
        if not ks:
            return 0
        stmt = (
            update(outbox_t)
            .where(self._outbox_where(ks))
            .values(attempts=outbox_t.c.attempts + 1, last_attempt_s=time.time(), last_error=error)
        )
        with self._lock:
            return self._write(lambda c: c.execute(stmt).rowcount, "attempt")

    def outbox_park(
        self, keys: Iterable[RecordKey | HeadingRecord | OutboxEntry], reason: str
    ) -> int:
        """Set records aside that the server refuses for good: kept, unsent, not peeked."""
        ks = self._keys(keys)
        if not ks:
            return 0
        stmt = update(outbox_t).where(self._outbox_where(ks)).values(parked=True, last_error=reason)
        with self._lock:
            n = self._write(lambda c: c.execute(stmt).rowcount, "park")
        # the uplink logs refusals itself, rate-limited: a bad stream would flood this line
        log.debug("storage.outbox_parked", count=n, reason=reason)
        return n

    def outbox_parked(self, top: int = 5) -> tuple[int, list[tuple[str, int]]]:
        """How many records are parked, and the `top` commonest reasons with their counts."""
        q = (
            select(outbox_t.c.last_error, func.count())
            .where(outbox_t.c.parked.is_(True))
            .group_by(outbox_t.c.last_error)
            .order_by(func.count().desc(), outbox_t.c.last_error)
        )
        rows = self._read(lambda c: c.execute(q).all())
        total = sum(int(n) for _, n in rows)
        return total, [(str(reason or ""), int(n)) for reason, n in rows[:top]]

    def outbox_unpark(self) -> int:
        """Put every parked record back in line (e.g. after a server fix)."""
        stmt = update(outbox_t).where(outbox_t.c.parked.is_(True)).values(parked=False)
        with self._lock:
            return self._write(lambda c: c.execute(stmt).rowcount, "unpark")

    def outbox_count(self, *, include_parked: bool = True) -> int:
        q = select(func.count()).select_from(outbox_t)
        if not include_parked:
            q = q.where(outbox_t.c.parked.is_(False))
        return int(self._read(lambda c: c.execute(q).scalar()))

    # -- size and retention ---------------------------------------------------------------

    def size(self) -> StorageSize:
        """Bytes the database takes (SQLite: main file, WAL, free pages; PostgreSQL: the
        total relation size of the gyrogate tables)."""
        if self._path is None:
            names = [t.name for t in TABLES]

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
                    ).scalar()
                )

            return StorageSize(self._read(q), 0, 0)
        page_size, page_count, free_count = self._pragmas(
            "page_size", "page_count", "freelist_count"
        )
        wal = self._path.with_name(self._path.name + "-wal")
        try:
            wal_bytes = wal.stat().st_size
        except FileNotFoundError:
            wal_bytes = 0
        return StorageSize(page_size * page_count, wal_bytes, page_size * free_count)

    def _pragmas(self, *names: str) -> list[int]:
        raw = self.engine.raw_connection()
        try:
            cur = raw.cursor()
            out = []
            for name in names:
                cur.execute(f"PRAGMA {name}")
                out.append(int(cur.fetchone()[0]))
            cur.close()
            return out
        except Exception as e:
            typed = translate(e)
            if typed is None:
                raise
            raise typed from e
        finally:
            raw.close()

    def checkpoint(
        self, mode: Literal["PASSIVE", "FULL", "RESTART", "TRUNCATE"] = "PASSIVE"
    ) -> None:
        """Copy the WAL into the main file (SQLite; TRUNCATE also empties the WAL file).
        Skipped, with a debug line, when readers keep it from running now."""
        if self._path is None:
            return
        raw = self.engine.raw_connection()
        try:
            cur = raw.cursor()
            cur.execute(f"PRAGMA wal_checkpoint({mode})")
            cur.fetchall()
            cur.close()
        except Exception as e:  # a checkpoint that cannot run now runs at the next commit
            log.debug("storage.checkpoint_skipped", mode=mode, error=str(e))
        finally:
            raw.close()

    def integrity_check(self) -> str:
        """SQLite's PRAGMA integrity_check ("ok" when the file is sound); "ok" on PostgreSQL."""
        if not is_sqlite(self.engine):
            return "ok"
        raw = self.engine.raw_connection()
        try:
            cur = raw.cursor()
            cur.execute("PRAGMA integrity_check")
            return "\n".join(str(r[0]) for r in cur.fetchall())
        finally:
            raw.close()

    def quick_check(self, timeout_s: float = 10.0) -> str:
        """SQLite's PRAGMA quick_check, stopped after timeout_s: "ok", the problems found,
        or "not finished" when time ran out (a large file on a slow card: it is then not
        judged). "ok" on PostgreSQL."""
        if not is_sqlite(self.engine):
            return "ok"
        deadline = time.monotonic() + timeout_s
        raw = self.engine.raw_connection()
        try:
            dbapi = raw.driver_connection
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

    def _can_recover(self) -> bool:
        # A card that corrupts every new file too would otherwise set one aside per write:
        # at most one recovery a minute, and a few in all; then the errors reach the caller.
        recent = self.stats.recoveries[-1]["t_unix_s"] if self.stats.recoveries else None
        return (
            self.on_corrupt == "recover"
            and not self.read_only
            and self._path is not None
            and self._engine_factory is not None
            and len(self.stats.recoveries) < _MAX_RECOVERIES
            and (recent is None or time.time() - recent >= _RECOVERY_INTERVAL_S)
        )

    def recover_from_corruption(self, reason: str) -> dict:
        """The database file is corrupt: set it aside (recovery.set_aside), start a new one
        at the same path and carry over what it can read of the old one (the next block and
        heading seqs, every readable record still in the outbox, the current acquisition
        settings). Logged (storage.corrupt_recovered) and listed in stats.recoveries; returns
        that entry. Only for a writer opened with on_corrupt="recover"."""
        if not self._can_recover():
            raise StorageError(f"cannot recover {self._path}: {reason}")
        with self._lock:
            self.engine.dispose()
            aside = recovery.set_aside(self._path)
            carry = recovery.salvage(aside)
            # This writer's own counters are exact (one writer per file): they win over what
            # salvage could read or had to guess.
            carry.next_block_seq = self._next_seq
            carry.next_heading_seq.update(self._heading_next)
            self.engine = self._engine_factory()
            self._w = writer(self.engine)
            self._generation += 1
            migrate(self.engine)
            entry = self._adopt(carry, reason, aside)
            if self._config is not None:
                self._config_id = None
                self.set_config(self._config)
        return entry

    def _adopt(self, carry: recovery.Carry, reason: str, aside: Path) -> dict:
        """Seed a new, empty database with what was carried over from a corrupt one."""
        with self._w.begin() as conn:
            self._set_counter(conn, _BLOCKS_EVICTED, carry.next_block_seq - 1)
            for vehicle, nxt in carry.next_heading_seq.items():
                self._set_counter(conn, _HEADINGS_EVICTED + vehicle, nxt - 1)
            if carry.heading_seq_floor:
                self._set_counter(conn, _HEADINGS_FLOOR, carry.heading_seq_floor)
            heading_cols = {c.name for c in headings.c}
            outbox_cols = {c.name for c in outbox_t.c}
            for h, o in carry.outbox:
                conn.execute(insert(headings), {k: v for k, v in h.items() if k in heading_cols})
                conn.execute(insert(outbox_t), {k: v for k, v in o.items() if k in outbox_cols})
        self._next_seq = carry.next_block_seq
        self._heading_next = dict(carry.next_heading_seq)
        self._corrupt_seen.clear()
        entry = {
            "t_unix_s": time.time(),
            "reason": reason,
            "set_aside": str(aside),
            "records_carried": len(carry.outbox),
            "next_block_seq": carry.next_block_seq,
            "heading_seq_floor": carry.heading_seq_floor or None,
            "unreadable": carry.unreadable[:20],
        }
        self.stats.recoveries.append(entry)
        self.stats.last_error = f"database corrupt, set aside as {aside.name}: {reason}"
        self.stats.last_error_s = entry["t_unix_s"]
        log.error(
            "storage.corrupt_recovered",
            path=str(self._path),
            reason=reason,
            set_aside=str(aside),
            records_carried=len(carry.outbox),
            next_block_seq=carry.next_block_seq,
            unreadable=carry.unreadable[:20] or None,
            note="recording goes on in a new database",
        )
        return entry

    def _ensure_reserve(self) -> None:
        path = self._reserve_path
        if path is None:
            return
        try:
            if path.exists() and path.stat().st_size >= self.reserve_bytes:
                return
            fs = os.statvfs(path.parent)
            if fs.f_bavail * fs.f_frsize < self.reserve_bytes + self.free_bytes_kept():
                return
            fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
            try:
                os.posix_fallocate(fd, 0, self.reserve_bytes)
            finally:
                os.close(fd)
        except OSError as e:
            path.unlink(missing_ok=True)
            log.warning("storage.reserve_failed", path=str(path), error=str(e))

    def _release_reserve(self) -> bool:
        """Delete the reserve file; True when there was one."""
        path = self._reserve_path
        if path is None or not path.exists():
            return False
        size = path.stat().st_size
        path.unlink(missing_ok=True)
        log.warning("storage.reserve_released", path=str(path), bytes=size)
        return True

    def keep_free_for(self, name: str, nbytes: int) -> None:
        """Leave `nbytes` more free on the database's filesystem for another file written
        there (`name`: e.g. the estimator state, replaced by a write and a rename), on top of
        min_free_bytes; a later call for the same name replaces the figure."""
        self._keep_free[name] = max(0, int(nbytes))

    def free_bytes_kept(self) -> int:
        """The room retention leaves free on the filesystem: min_free_bytes plus what
        keep_free_for asked for."""
        return self.min_free_bytes + sum(self._keep_free.values())

    def budget_bytes(self, size: StorageSize | None = None) -> tuple[int | None, str]:
        """The bound used_bytes must stay under now, and what sets it.

        It is max_bytes, or less when the filesystem is short of room: the database may then
        use its own file and WAL plus the filesystem's free space above min_free_bytes.
        Returns (None, "unbounded") when neither applies.
        """
        bound, reason = self.max_bytes, "retention"
        keep = self.free_bytes_kept()
        if self._path is not None and keep:
            size = size or self.size()
            try:
                fs = os.statvfs(self._path.parent)
            except OSError:
                return bound, reason
            room = size.total_bytes + fs.f_bavail * fs.f_frsize - keep
            if bound is None or room < bound:
                bound, reason = room, "disk space"
        return bound, ("unbounded" if bound is None else reason)

    def enforce_retention(self) -> int:
        """Evict when used_bytes exceeds budget_bytes(), down to low_water of it (less the
        WAL's share); returns the number of rows evicted."""
        if self.read_only:
            return 0
        with self._lock:
            self._ensure_reserve()
            size = self.size()
            bound, reason = self.budget_bytes(size)
            if bound is None or size.used_bytes <= bound:
                return 0
            # The WAL refills up to its checkpoint threshold after every eviction: leave room
            # for it below the low-water mark, or each refill would trigger another eviction.
            target = max(bound * self.low_water - self._wal_cap_bytes, bound * 0.5)
            return self._evict_down_to(int(target), reason)

    def _evict_down_to(self, target_bytes: int, reason: str) -> int:
        evicted = 0
        # PostgreSQL reuses the space of deleted rows only after VACUUM, so its size does not
        # drop at once: one round, sized from the excess, is all that can be judged there.
        rounds = 8 if self._path is not None else 1
        if self._path is not None and self.size().wal_bytes:
            self.checkpoint("TRUNCATE")
        for _ in range(rounds):
            size = self.size()
            excess = size.used_bytes - target_bytes
            if excess <= 0:
                break
            per_block = self._block_bytes + _ROW_OVERHEAD_BYTES
            n = self._evict_oldest_blocks(max(1, math.ceil(excess / per_block)), reason, size)
            if n == 0:
                n = self._evict_sent_records(reason, size)
            if n == 0:
                if not self._over_budget_logged:
                    self._over_budget_logged = True
                    log.warning(
                        "storage.over_budget",
                        used_bytes=size.used_bytes,
                        budget_bytes=target_bytes,
                        outbox=self.outbox_count(),
                        note="only unsent records are left; they are kept",
                    )
                break
            evicted += n
            if self._path is not None:
                self.checkpoint("TRUNCATE")
        return evicted

    def _evict_for_space(self) -> int:
        """After a full disk: evict the oldest 5 % of the blocks (at least 8)."""
        with self._lock:
            size = self.size()
            rng = self.block_seq_range()
            n = 8 if rng is None else max(8, (rng[1] - rng[0] + 1) // 20)
            got = self._evict_oldest_blocks(n, "disk full", size)
            if got == 0:
                got = self._evict_sent_records("disk full", size)
            if got and self._path is not None:
                self.checkpoint("RESTART")
            return got

    def _evict_oldest_blocks(self, n: int, reason: str, size: StorageSize) -> int:
        def fn(conn: Connection):
            rows = conn.execute(
                select(blocks.c.seq, blocks.c.t_first_s, blocks.c.t_last_s)
                .order_by(blocks.c.seq)
                .limit(n)
            ).all()
            if not rows:
                return None
            conn.execute(delete(blocks).where(blocks.c.seq <= rows[-1].seq))
            prev = self._counter(conn, _BLOCKS_EVICTED) or 0
            self._set_counter(conn, _BLOCKS_EVICTED, max(prev, rows[-1].seq))
            return rows[0], rows[-1], len(rows)

        got = self._write(fn, "evict", evict_on_full=False)
        if got is None:
            return 0
        first, last, count = got
        self.stats.blocks_evicted += count
        log.info(
            "storage.evicted",
            kind="blocks",
            count=count,
            seq_first=first.seq,
            seq_last=last.seq,
            t_first_s=first.t_first_s,
            t_last_s=last.t_last_s,
            reason=reason,
            used_bytes=size.used_bytes,
            max_bytes=self.max_bytes,
        )
        return count

    def _evict_sent_records(self, reason: str, size: StorageSize, batch: int = 1000) -> int:
        """Oldest acknowledged heading records and oldest fixes (only once no block is left)."""
        unsent = select(outbox_t.c.seq).where(
            and_(outbox_t.c.vehicle == headings.c.vehicle, outbox_t.c.seq == headings.c.seq)
        )

        def fn(conn: Connection):
            recs = conn.execute(
                select(headings.c.vehicle, headings.c.seq, headings.c.t_s)
                .where(~unsent.exists())
                .order_by(headings.c.t_s)
                .limit(batch)
            ).all()
            if recs:
                conn.execute(
                    delete(headings).where(
                        tuple_(headings.c.vehicle, headings.c.seq).in_(
                            [(r.vehicle, r.seq) for r in recs]
                        )
                    )
                )
                top: dict[str, int] = {}
                for r in recs:
                    top[r.vehicle] = max(top.get(r.vehicle, 0), int(r.seq))
                for vehicle, seq in top.items():
                    name = _HEADINGS_EVICTED + vehicle
                    self._set_counter(conn, name, max(seq, self._counter(conn, name) or 0))
            fx = conn.execute(
                select(fixes.c.id, fixes.c.t_s).order_by(fixes.c.t_s, fixes.c.id).limit(batch)
            ).all()
            if fx:
                conn.execute(delete(fixes).where(fixes.c.id.in_([r.id for r in fx])))
            return recs, fx

        recs, fx = self._write(fn, "evict", evict_on_full=False)
        if recs:
            self.stats.records_evicted += len(recs)
            log.info(
                "storage.evicted",
                kind="heading_records",
                count=len(recs),
                t_first_s=recs[0].t_s,
                t_last_s=recs[-1].t_s,
                reason=reason,
                used_bytes=size.used_bytes,
                max_bytes=self.max_bytes,
            )
        if fx:
            self.stats.fixes_evicted += len(fx)
            log.info(
                "storage.evicted",
                kind="fixes",
                count=len(fx),
                t_first_s=fx[0].t_s,
                t_last_s=fx[-1].t_s,
                reason=reason,
                used_bytes=size.used_bytes,
                max_bytes=self.max_bytes,
            )
        return len(recs) + len(fx)
