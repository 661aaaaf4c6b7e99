"""A corrupt SQLite recording database: set it aside, and take out of it what a new one
needs to go on (the next sequence numbers, the records still in the outbox).

Used by BlockStore when it finds its file corrupt at open (PRAGMA quick_check, or a file
that is no database at all) or while it runs (a write or read fails with "database disk
image is malformed"). The corrupt file is never written again: it is renamed, with its WAL,
to `<name>.corrupt-<UTC time>` beside the new database, for export to salvage what else
can be read and for a person to look at.

Reads here use the sqlite3 module directly, row by row where a batch fails, so one bad page
costs the rows on it and no more.
"""

from __future__ import annotations

import contextlib
import shutil
import sqlite3
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from gyrogate.log import get_logger

log = get_logger("gyrogate.storage")

R = TypeVar("R")

_SIDE_FILES = ("-wal", "-shm")
# Rows probed one by one past an unreadable stretch whose end cannot be read either.
_PROBE_PAST_UNKNOWN_END = 65536
_HEADER_DB_SIZE_OFFSET = 28  # "in-header database size", in pages (sqlite.org/fileformat)


@dataclass
class Carry:
    """What a new database takes over from a corrupt one."""

    next_block_seq: int = 1
    next_heading_seq: dict[str, int] = field(default_factory=dict)
    # (heading row, outbox row) pairs as column -> value mappings, oldest first.
    outbox: list[tuple[dict[str, Any], dict[str, Any]]] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)
    # Every heading seq (any vehicle) from now on is above this one.
    heading_seq_floor: int = 0


def set_aside(path: Path) -> Path:
    """Rename a database file and its WAL and shared-memory files to
    `<name>.corrupt-<UTC time>` (the WAL keeps its suffix, so SQLite still pairs them)."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = path.with_name(f"{path.name}.corrupt-{stamp}")
    n = 1
    while aside.exists():
        n += 1
        aside = path.with_name(f"{path.name}.corrupt-{stamp}-{n}")
    for suffix in _SIDE_FILES:
        side = path.with_name(path.name + suffix)
        with contextlib.suppress(FileNotFoundError):
            side.rename(aside.with_name(aside.name + suffix))
    with contextlib.suppress(FileNotFoundError):
        path.rename(aside)
    return aside


def scan_rows(
    fetch_batch: Callable[[int, int], Sequence[R]],
    fetch_one: Callable[[int], R | None],
    key_of: Callable[[R], int],
    top_key: Callable[[], int | None],
    on_unreadable: Callable[[int, int], None],
    *,
    start_after: int = 0,
    batch: int = 256,
    corrupt: type[BaseException] | tuple[type[BaseException], ...] = sqlite3.DatabaseError,
) -> Iterator[R]:
    """Rows in key order (key > start_after), `batch` at a time; where a batch cannot be
    read, key by key up to the next readable row, telling on_unreadable(first, last) of each
    stretch of keys that could not be read. fetch_batch(after, n), fetch_one(key) (None:
    no such row), top_key() (the largest key, or None when it cannot be read either).
    """
    last = start_after
    top: int | None = None
    top_known = False
    while True:
        try:
            rows = fetch_batch(last, batch)
        except corrupt:
            if not top_known:
                try:
                    top = top_key()
                except corrupt:
                    top = None
                top_known = True
            end = top if top is not None else last + _PROBE_PAST_UNKNOWN_END
            row: R | None = None
            bad_first: int | None = None
            bad_last = last
            key = last
            while key < end and row is None:
                key += 1
                try:
                    row = fetch_one(key)
                except corrupt:
                    bad_first = key if bad_first is None else bad_first
                    bad_last = key
            if bad_first is not None:
                on_unreadable(bad_first, bad_last)
            if row is None:
                return
            last = key
            yield row
            continue
        if not rows:
            return
        for r in rows:
            last = key_of(r)
            yield r


def _connect(path: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=1.0)
    conn.row_factory = sqlite3.Row
    return conn


def _table_rows(conn: sqlite3.Connection, table: str, carry: Carry) -> Iterator[sqlite3.Row]:
    def batch_rows(after: int, n: int) -> list[sqlite3.Row]:
        q = f"SELECT rowid AS _rowid, * FROM {table} WHERE rowid > ? ORDER BY rowid LIMIT ?"
        return conn.execute(q, (after, n)).fetchall()

    def one(key: int) -> sqlite3.Row | None:
        q = f"SELECT rowid AS _rowid, * FROM {table} WHERE rowid = ?"
        row: sqlite3.Row | None = conn.execute(q, (key,)).fetchone()
        return row

    def top() -> int | None:
        top_rowid: int | None = conn.execute(f"SELECT max(rowid) FROM {table}").fetchone()[0]
        return top_rowid

    def unreadable(first: int, last: int) -> None:
        carry.unreadable.append(f"{table} rows {first}-{last}")

    yield from scan_rows(batch_rows, one, lambda r: int(r["_rowid"]), top, unreadable)


def _best_effort(carry: Carry, what: str, fn: Callable[[], None]) -> None:
    try:
        fn()
    except sqlite3.Error as e:
        carry.unreadable.append(f"{what}: {e}")


def salvage(path: Path) -> Carry:
    """salvage_rows, and where the highest seqs could not be read, a jump past every seq the
    file could have held (a block row takes over 1 KiB, a heading record with its outbox
    entry over 64 bytes): a gap in seq is harmless, but the fleet server takes a reused
    (vehicle, seq) for a duplicate and drops it."""
    carry = salvage_rows(path)
    size = max(_stated_bytes(path), 0)
    for suffix in ("", *_SIDE_FILES[:1]):
        with contextlib.suppress(OSError):
            size += path.with_name(path.name + suffix).stat().st_size
    if any(u.startswith(("whole file", "blocks", "counters")) for u in carry.unreadable):
        carry.next_block_seq += size // 1024 + 1
    if any(
        u.startswith(("whole file", "headings", "counters", "outbox")) for u in carry.unreadable
    ):
        top = max(carry.next_heading_seq.values(), default=1)
        carry.heading_seq_floor = top + size // 64 + 1
        for vehicle in carry.next_heading_seq:
            carry.next_heading_seq[vehicle] = carry.heading_seq_floor + 1
    return carry


def _stated_bytes(path: Path) -> int:
    """The database size its header states (a truncated file was that large), 0 when the
    header cannot say."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(32)
    except OSError:
        return 0
    if len(head) < 32 or not head.startswith(b"SQLite format 3\0"):
        return 0
    page_size = int.from_bytes(head[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    return page_size * int.from_bytes(head[28:32], "big")


def salvage_rows(path: Path) -> Carry:
    """What can be read of a corrupt database: the highest block seq and heading seqs (from
    the rows and from the eviction counters), and every readable record still in the
    outbox. Nothing here raises for a corrupt or unreadable file: what could not be read is
    listed in Carry.unreadable.

    A truncated file is read through a copy whose header no longer states the database
    size (SQLite then goes by the file's size and reads the pages that are left)."""
    carry = _salvage(path)
    if not carry.unreadable or not carry.unreadable[0].startswith("whole file"):
        return carry
    copy = path.with_name(path.name + ".salvage")
    try:
        shutil.copyfile(path, copy)
        with open(copy, "r+b") as fh:
            fh.seek(_HEADER_DB_SIZE_OFFSET)
            fh.write(b"\0\0\0\0")
        again = _salvage(copy)
    except OSError as e:  # no room for the copy on a full card: what we have stands
        carry.unreadable.append(f"truncated-file copy: {e}")
        return carry
    finally:
        for suffix in ("", *_SIDE_FILES):
            copy.with_name(copy.name + suffix).unlink(missing_ok=True)
    again.unreadable.insert(0, "read through a copy with the header's database size cleared")
    return again


def _salvage(path: Path) -> Carry:
    carry = Carry()
    try:
        conn = _connect(path)
        conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
    except sqlite3.Error as e:
        carry.unreadable.append(f"whole file: {e}")
        return carry
    try:

        def counters() -> None:
            for name, value in conn.execute("SELECT name, value FROM counters").fetchall():
                if name == "blocks.evicted_through":
                    carry.next_block_seq = max(carry.next_block_seq, int(value) + 1)
                elif name.startswith("headings.evicted_through:"):
                    vehicle = name.split(":", 1)[1]
                    nxt = max(carry.next_heading_seq.get(vehicle, 1), int(value) + 1)
                    carry.next_heading_seq[vehicle] = nxt

        def top_block() -> None:
            top = conn.execute("SELECT max(seq) FROM blocks").fetchone()[0]
            carry.next_block_seq = max(carry.next_block_seq, int(top or 0) + 1)

        def top_headings() -> None:
            q = "SELECT vehicle, max(seq) FROM headings GROUP BY vehicle"
            for vehicle, top in conn.execute(q).fetchall():
                nxt = max(carry.next_heading_seq.get(vehicle, 1), int(top) + 1)
                carry.next_heading_seq[vehicle] = nxt

        def outbox() -> None:
            queued = [dict(r) for r in _table_rows(conn, "outbox", carry)]
            for row in queued:
                row.pop("_rowid", None)
                key = (row["vehicle"], row["seq"])
                try:
                    h = conn.execute(
                        "SELECT * FROM headings WHERE vehicle = ? AND seq = ?", key
                    ).fetchone()
                except sqlite3.DatabaseError:
                    h = None
                nxt = max(carry.next_heading_seq.get(key[0], 1), int(key[1]) + 1)
                carry.next_heading_seq[key[0]] = nxt
                if h is None:
                    carry.unreadable.append(f"heading record {key[0]}/{key[1]}")
                    continue
                carry.outbox.append((dict(h), row))

        _best_effort(carry, "counters", counters)
        _best_effort(carry, "blocks", top_block)
        _best_effort(carry, "headings", top_headings)
        _best_effort(carry, "outbox", outbox)
    finally:
        conn.close()
    carry.outbox.sort(key=lambda pair: (pair[0]["vehicle"], pair[0]["seq"]))
    return carry
