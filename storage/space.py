"""Room on the card: the retention bound, the free space the filesystem must keep, the reserve
file, and eviction.

Retention keeps StorageSize.used_bytes (live pages of the main file plus the WAL) under
`max_bytes`, and under what the filesystem still has room for (budget_bytes): when it is
exceeded, the oldest raw blocks are evicted down to `low_water` of the bound; only when no
block is left are heading records that the server acknowledged, and GPS fixes, evicted,
oldest first. Records still in the outbox (parked ones included) are never evicted. Each
eviction is one log line (event storage.evicted).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from sqlalchemy import Connection, Engine, and_, delete, func, select, tuple_

from gyrogate.log import get_logger
from gyrogate.storage.dialect import SqliteDialect
from gyrogate.storage.models import StorageSize
from gyrogate.storage.rows import AnyRow
from gyrogate.storage.schema import blocks, fixes, headings
from gyrogate.storage.schema import outbox as outbox_t
from gyrogate.storage.transactions import BLOCKS_EVICTED, HEADINGS_EVICTED, Transactions

log = get_logger("gyrogate.storage")

_ROW_OVERHEAD_BYTES = 64  # record header, cell pointer and page slack per block row


class SpaceManager(Transactions):
    """max_bytes: retention bound on StorageSize.used_bytes, bytes (None: unbounded).
    low_water: eviction goes down to this fraction of the bound.

    It reads the outbox's rows (to keep them) but not its API: a store is a SpaceManager and
    an Outbox side by side over the same transactions."""

    def __init__(
        self,
        engine: Engine,
        *,
        max_bytes: int | None,
        low_water: float,
        full_retries: int,
        read_only: bool,
    ) -> None:
        if max_bytes is not None and max_bytes <= 0:
            raise ValueError(f"max_bytes={max_bytes} must be positive")
        if not 0.0 < low_water <= 1.0:
            raise ValueError(f"low_water={low_water} must be in (0, 1]")
        super().__init__(engine, full_retries=full_retries, read_only=read_only)
        self.max_bytes = max_bytes
        self.low_water = low_water
        self._block_bytes = 40 * 32  # the last block's size: sizes an eviction
        self._over_budget_logged = False
        self._keep_free: dict[str, int] = {}
        self._wal_cap_bytes = 0
        self.min_free_bytes = 0
        self._reserve_path: Path | None = None
        self.reserve_bytes = 0

    def _init_space(self, min_free_bytes: int | None) -> None:
        """Once the schema is there: the WAL's share, the free space to keep, the reserve.

        min_free_bytes: SQLite only: room to leave free on the filesystem (default: twice
        the WAL checkpoint threshold, at most a tenth of the filesystem)."""
        self._wal_cap_bytes = self.dialect.wal_cap_bytes(self.engine)
        if min_free_bytes is None and self.dialect.file is not None:
            fs = self.dialect.filesystem()
            fs_bytes = fs[0] if fs is not None else 0
            min_free_bytes = min(2 * self._wal_cap_bytes, fs_bytes // 10)
        self.min_free_bytes = max(0, min_free_bytes or 0)
        # A file of our own that holds back room for a checkpoint and an eviction, released
        # when the filesystem is full (another process may have taken the last byte).
        if isinstance(self.dialect, SqliteDialect) and self.min_free_bytes:
            self._reserve_path = self.dialect.sibling("-reserve")
            self.reserve_bytes = min(self._wal_cap_bytes + 65536, self.min_free_bytes)
            if not self.read_only:
                self._ensure_reserve()

    def size(self) -> StorageSize:
        """Bytes the database takes (SQLite: main file, WAL, free pages; PostgreSQL: the
        total relation size of the gyrogate tables)."""
        return self.dialect.size(self.engine, self._read)

    def block_seq_range(self) -> tuple[int, int] | None:
        """(oldest, newest) stored block seq, None when there is none."""
        lo, hi = self._read(
            lambda c: c.execute(select(func.min(blocks.c.seq), func.max(blocks.c.seq))).one()
        )
        return None if lo is None else (int(lo), int(hi))

    # -- the reserve and the free space kept ----------------------------------------------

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
        if self.dialect.file is not None and keep:
            size = size or self.size()
            fs = self.dialect.filesystem()
            if fs is None:
                return bound, reason
            room = size.total_bytes + fs[1] - keep
            if bound is None or room < bound:
                bound, reason = room, "disk space"
        return bound, ("unbounded" if bound is None else reason)

    # -- eviction -------------------------------------------------------------------------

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
        if self.size().wal_bytes:
            self.checkpoint("TRUNCATE")
        for _ in range(self.dialect.eviction_rounds):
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
                        outbox=self._read(
                            lambda c: c.execute(
                                select(func.count()).select_from(outbox_t)
                            ).scalar_one()
                        ),
                        note="only unsent records are left; they are kept",
                    )
                break
            evicted += n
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
            if got:
                self.checkpoint("RESTART")
            return got

    def _evict_oldest_blocks(self, n: int, reason: str, size: StorageSize) -> int:
        def fn(conn: Connection) -> tuple[AnyRow, AnyRow, int] | None:
            rows = conn.execute(
                select(blocks.c.seq, blocks.c.t_first_s, blocks.c.t_last_s)
                .order_by(blocks.c.seq)
                .limit(n)
            ).all()
            if not rows:
                return None
            conn.execute(delete(blocks).where(blocks.c.seq <= rows[-1].seq))
            prev = self._counter(conn, BLOCKS_EVICTED) or 0
            self._set_counter(conn, BLOCKS_EVICTED, max(prev, rows[-1].seq))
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

        def fn(conn: Connection) -> tuple[list[AnyRow], list[AnyRow]]:
            recs = list(
                conn.execute(
                    select(headings.c.vehicle, headings.c.seq, headings.c.t_s)
                    .where(~unsent.exists())
                    .order_by(headings.c.t_s)
                    .limit(batch)
                ).all()
            )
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
                    name = HEADINGS_EVICTED + vehicle
                    self._set_counter(conn, name, max(seq, self._counter(conn, name) or 0))
            fx = list(
                conn.execute(
                    select(fixes.c.id, fixes.c.t_s).order_by(fixes.c.t_s, fixes.c.id).limit(batch)
                ).all()
            )
            if fx:
                conn.execute(delete(fixes).where(fixes.c.id.in_([r.id for r in fx])))
            return recs, fx

        recs, fx = self._write(fn, "evict", evict_on_full=False)
        for kind, rows in (("heading_records", recs), ("fixes", fx)):
            if not rows:
                continue
            if kind == "fixes":
                self.stats.fixes_evicted += len(rows)
            else:
                self.stats.records_evicted += len(rows)
            log.info(
                "storage.evicted",
                kind=kind,
                count=len(rows),
                t_first_s=rows[0].t_s,
                t_last_s=rows[-1].t_s,
                reason=reason,
                used_bytes=size.used_bytes,
                max_bytes=self.max_bytes,
            )
        return len(recs) + len(fx)
