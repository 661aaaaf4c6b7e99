"""BlockStore: the recording database of one gateway (raw blocks, fixes, heading records,
the uplink outbox) with bounded size.

A synchronous API: the daemon calls it from one storage thread, off the event loop. Every
write is one transaction; a block is durable when append_block returns (see engine.py for
what synchronous=FULL and NORMAL promise). Sequence numbers (block seq, heading seq per
vehicle) continue after a restart and after retention removed the rows that held them.

The store is built in parts, each with its own reason to change: transactions.py (reads,
writes, typed errors, the retry on a full disk), outbox.py (heading records and their
delivery), space.py (retention, free space, the reserve, eviction), dialect.py (what SQLite
and PostgreSQL do differently), rows.py (value types to rows and back). This module holds
what is left: opening and recovering the database file, the blocks, the fixes and the
acquisition settings they were recorded with. A full disk or page budget
(StorageFullError) during a write releases the reserve file, checkpoints, evicts a slice of
the oldest blocks and retries; the error reaches the caller only when nothing more can be
evicted. storage/README.md has the figures behind these choices.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
from sqlalchemy import (
    ColumnElement,
    Connection,
    Engine,
    Table,
    and_,
    func,
    insert,
    select,
    text,
)
from sqlalchemy import exc as sa_exc

from gyrogate.log import get_logger
from gyrogate.records import GpsFix
from gyrogate.storage import recovery
from gyrogate.storage.blockcodec import decode_block, encode_block
from gyrogate.storage.engine import Synchronous, make_engine, sqlite_path, writer
from gyrogate.storage.errors import (
    CorruptBlockError,
    DatabaseCorruptError,
    SchemaTooNewError,
    StorageError,
    translate,
)
from gyrogate.storage.migrations import HEAD, current_version, migrate
from gyrogate.storage.models import Block, ImuConfig
from gyrogate.storage.outbox import Outbox, RecordKey
from gyrogate.storage.rows import AnyRow, config_from_row, config_row, fix_from_row, fix_row
from gyrogate.storage.schema import blocks, config_snapshots, fixes, headings
from gyrogate.storage.schema import outbox as outbox_t
from gyrogate.storage.space import SpaceManager
from gyrogate.storage.transactions import BLOCKS_EVICTED, HEADINGS_EVICTED, HEADINGS_FLOOR

__all__ = ["BlockStore", "RecordKey", "wal_pages_for"]

log = get_logger("gyrogate.storage")

_MAX_RECOVERIES = 5  # corrupt files set aside by one store
_RECOVERY_INTERVAL_S = 60.0
# One statement for every block: built once, so a block's write does not build it anew and
# SQLAlchemy finds its compiled form by the same object (one block's write is about a third
# of the storage thread's work outside the fsync).
_INSERT_BLOCK = insert(blocks)


def wal_pages_for(max_bytes: int | None) -> int:
    """WAL checkpoint threshold, in pages: SQLite's default of 1000 (4 MiB), but at most
    about 5 % of the bound (retention or filesystem size), so that the WAL cannot crowd out
    the recording."""
    if max_bytes is None:
        return 1000
    return max(8, min(1000, max_bytes // 4096 // 20))


def _bound_for_wal(target: str | os.PathLike[str], max_bytes: int | None) -> int | None:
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


class BlockStore(SpaceManager, Outbox):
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
        super().__init__(
            engine,
            max_bytes=max_bytes,
            low_water=low_water,
            full_retries=full_retries,
            read_only=read_only,
        )
        self.retention_check_every = max(1, retention_check_every)
        self._config_id: int | None = None
        self._config: ImuConfig | None = None
        self.on_corrupt: Literal["raise", "recover"] = "raise"
        self._engine_factory: Callable[[], Engine] | None = None
        self._since_check = 0
        self._corrupt_seen: set[int] = set()
        if not read_only:
            self.dialect.lock_writer()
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
            self._init_space(min_free_bytes)
        except BaseException:
            self.dialect.unlock_writer()
            raise

    @classmethod
    def open(
        cls,
        target: str | os.PathLike[str],
        *,
        max_bytes: int | None = None,
        synchronous: Synchronous = "FULL",
        max_page_count: int | None = None,
        pg_schema: str | None = None,
        on_corrupt: Literal["raise", "recover"] = "raise",
        quick_check_s: float = 10.0,
        **kwargs: Any,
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
            if not recover or path is None:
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
            if not self.read_only:
                self.checkpoint("TRUNCATE")
            self.engine.dispose()
            self.dialect.unlock_writer()

    def __enter__(self) -> BlockStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- sequence numbers -----------------------------------------------------------------

    def _load_next_block_seq(self) -> int:
        def q(conn: Connection) -> int:
            top = conn.execute(select(func.max(blocks.c.seq))).scalar()
            evicted = self._counter(conn, BLOCKS_EVICTED)
            return max(top or 0, evicted or 0) + 1

        return self._read(q)

    @property
    def next_block_seq(self) -> int:
        """The seq the next append_block will get (1 for an empty new database)."""
        return self._next_seq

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
                    .values(config_row(config, digest))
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
        return config_from_row(row)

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
                lambda conn: conn.execute(_INSERT_BLOCK, {**row, "config_id": self._config_id}),
                "block",
            )
            self._next_seq = seq + 1
            self._block_bytes = len(enc.words) + len(enc.t_s)
            self.stats.blocks_written += 1
            self._since_check += 1
            if self._since_check >= self.retention_check_every and (
                self.max_bytes is not None or self.dialect.file is not None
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
            if reason is not None or w is None or t is None:
                if on_corrupt == "raise":
                    raise CorruptBlockError(r.seq, reason or "unreadable")
                continue
            yield Block(r.seq, r.t_first_s, r.t_last_s, w, t, r.config_id)

    def _rows(
        self,
        start_seq: int | None,
        stop_seq: int | None,
        t_start_s: float | None,
        t_stop_s: float | None,
        batch: int,
    ) -> Iterator[tuple[AnyRow, np.ndarray | None, np.ndarray | None, str | None]]:
        """(row, words, t_s, None) for sound rows, (row, None, None, reason) for corrupt ones
        (each reported once per store)."""
        conds: list[ColumnElement[bool]] = []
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

    def _scan(
        self,
        table: Table,
        key: ColumnElement[int],
        conds: list[ColumnElement[bool]],
        start_after: int,
        batch: int,
    ) -> Iterator[AnyRow]:
        """Rows of `table` in `key` order after start_after, `batch` per read transaction;
        past a page of the file that cannot be read, key by key (recovery.scan_rows): every
        readable row is returned, the unreadable keys are logged and listed in
        stats.unreadable."""

        def fetch_batch(after: int, n: int) -> list[AnyRow]:
            q = select(table).where(and_(key > after, *conds)).order_by(key).limit(n)
            return self._read(lambda conn: list(conn.execute(q).all()), recover=False)

        def fetch_one(k: int) -> AnyRow | None:
            q = select(table).where(and_(key == k, *conds))
            return self._read(lambda conn: conn.execute(q).first(), recover=False)

        def top_key() -> int | None:
            top: int | None = self._read(
                lambda conn: conn.execute(select(func.max(key))).scalar(), recover=False
            )
            return top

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
            self._read(lambda c: c.execute(select(func.count()).select_from(blocks)).scalar_one())
        )

    # -- fixes ----------------------------------------------------------------------------

    def add_fixes(self, items: Iterable[GpsFix]) -> int:
        """Store GPS fixes in one transaction; returns how many."""
        rows = [fix_row(f) for f in items]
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
            conds: list[ColumnElement[bool]] = []
            if t_start_s is not None:
                conds.append(fixes.c.t_s >= t_start_s)
            if t_stop_s is not None:
                conds.append(fixes.c.t_s < t_stop_s)
            rows = sorted(
                self._scan(fixes, fixes.c.id, conds, 0, 1024), key=lambda r: (r.t_s, r.id)
            )
        return [fix_from_row(r) for r in rows]

    def integrity_check(self) -> str:
        """SQLite's PRAGMA integrity_check ("ok" when the file is sound); "ok" on PostgreSQL."""
        return self.dialect.integrity_check(self.engine)

    def quick_check(self, timeout_s: float = 10.0) -> str:
        """SQLite's PRAGMA quick_check, stopped after timeout_s: "ok", the problems found,
        or "not finished" when time ran out (a large file on a slow card: it is then not
        judged). "ok" on PostgreSQL."""
        return self.dialect.quick_check(self.engine, timeout_s)

    # -- a corrupt database file ----------------------------------------------------------

    def _can_recover(self) -> bool:
        # A card that corrupts every new file too would otherwise set one aside per write:
        # at most one recovery a minute, and a few in all; then the errors reach the caller.
        recent = self.stats.recoveries[-1]["t_unix_s"] if self.stats.recoveries else None
        return (
            self.on_corrupt == "recover"
            and not self.read_only
            and self.dialect.file is not None
            and self._engine_factory is not None
            and len(self.stats.recoveries) < _MAX_RECOVERIES
            and (recent is None or time.time() - recent >= _RECOVERY_INTERVAL_S)
        )

    def recover_from_corruption(self, reason: str) -> dict[str, Any]:
        """The database file is corrupt: set it aside (recovery.set_aside), start a new one
        at the same path and carry over what it can read of the old one (the next block and
        heading seqs, every readable record still in the outbox, the current acquisition
        settings). Logged (storage.corrupt_recovered) and listed in stats.recoveries; returns
        that entry. Only for a writer opened with on_corrupt="recover"."""
        path = self.dialect.file
        factory = self._engine_factory
        if not self._can_recover() or path is None or factory is None:
            raise StorageError(f"cannot recover {path}: {reason}")
        with self._lock:
            self.engine.dispose()
            aside = recovery.set_aside(path)
            carry = recovery.salvage(aside)
            # This writer's own counters are exact (one writer per file): they win over what
            # salvage could read or had to guess.
            carry.next_block_seq = self._next_seq
            carry.next_heading_seq.update(self._heading_next)
            self.engine = factory()
            self._w = writer(self.engine)
            self._generation += 1
            migrate(self.engine)
            entry = self._adopt(carry, reason, aside)
            if self._config is not None:
                self._config_id = None
                self.set_config(self._config)
        return entry

    def _adopt(self, carry: recovery.Carry, reason: str, aside: Path) -> dict[str, Any]:
        """Seed a new, empty database with what was carried over from a corrupt one."""
        with self._w.begin() as conn:
            self._set_counter(conn, BLOCKS_EVICTED, carry.next_block_seq - 1)
            for vehicle, nxt in carry.next_heading_seq.items():
                self._set_counter(conn, HEADINGS_EVICTED + vehicle, nxt - 1)
            if carry.heading_seq_floor:
                self._set_counter(conn, HEADINGS_FLOOR, carry.heading_seq_floor)
            heading_cols = {c.name for c in headings.c}
            outbox_cols = {c.name for c in outbox_t.c}
            for h, o in carry.outbox:
                conn.execute(insert(headings), {k: v for k, v in h.items() if k in heading_cols})
                conn.execute(insert(outbox_t), {k: v for k, v in o.items() if k in outbox_cols})
        self._next_seq = carry.next_block_seq
        self._heading_next = dict(carry.next_heading_seq)
        self._corrupt_seen.clear()
        entry: dict[str, Any] = {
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
            path=str(self.dialect.file),
            reason=reason,
            set_aside=str(aside),
            records_carried=len(carry.outbox),
            next_block_seq=carry.next_block_seq,
            unreadable=carry.unreadable[:20] or None,
            note="recording goes on in a new database",
        )
        return entry
