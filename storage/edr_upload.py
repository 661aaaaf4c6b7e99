"""The event data recorder's upload: which parts of each frozen window the fleet's broker has.

A window that is complete (or interrupted by a power loss) goes up as its summary, then its
raw blocks in chunks of `blocks_per_chunk` (gyrogate.edr_wire, on `<prefix>/<vehicle>/edr`).
Progress is durable, in two tables of the recorder's file (`<db>.edr.sqlite`):

- `edr_upload`: one row per window whose upload began, with the chunking fixed then (a
  changed setting never renumbers a window half sent) and when the summary was accepted;
- `edr_upload_chunk`: one row per chunk the broker acknowledged (PUBACK);
- `edr_upload_gap`: one row per block found corrupt when its chunk was built (`_checked`,
  the one place the car checks a block before sending it: its CRC-32 and its size). A
  corrupt block (a bad card sector) goes as a gap, `[n, reason]` without its words, so the
  chunk stays valid and the fleet can complete and acknowledge the window; it is counted
  (`blocks_corrupt` in `progress()`, per window in `window_progress`) and logged once, as
  `edr.block_corrupt`, the first time it is found (a chunk built again finds the row).

So a restart resumes at the first chunk not acknowledged, never sends an accepted one again.
Both go with their window (ON DELETE CASCADE) when retention deletes an acknowledged one.
The window itself stays until the fleet, having stored every chunk, sends the `edr_ack`
command (uplink.commands): `acknowledge(edr_id)` then frees it for retention.

`next_message(vehicle)` gives the next message to send, oldest window first, the summary of
a window before its chunks: (edr_id, part, payload), part -1 for the summary and the chunk
index otherwise; `accepted(edr_id, part)` records one the broker acknowledged. A window
whose every part the broker has, left unacknowledged by the fleet for
`upload_resend_after_s`, is sent again from its summary (counted in `resends`, logged).
Like every SQLite statement of the daemon, its methods run on the storage thread.
"""

from __future__ import annotations

import math
import sqlite3
import time
from typing import Any

from gyrogate.edr_wire import Gap, RawBlock, chunk_message, summary_message
from gyrogate.log import get_logger
from gyrogate.storage.blockcodec import block_crc32
from gyrogate.storage.edr import EdrStore

log = get_logger("gyrogate.edr")

SUMMARY_PART = -1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS edr_upload (
    window_id INTEGER PRIMARY KEY REFERENCES edr_window(id) ON DELETE CASCADE,
    blocks_per_chunk INTEGER NOT NULL,
    blocks INTEGER NOT NULL,
    chunks INTEGER NOT NULL,
    summary_accepted_unix_s REAL,
    all_accepted_unix_s REAL,
    resends INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS edr_upload_chunk (
    window_id INTEGER NOT NULL REFERENCES edr_window(id) ON DELETE CASCADE,
    chunk INTEGER NOT NULL,
    accepted_unix_s REAL NOT NULL,
    PRIMARY KEY (window_id, chunk)
);
CREATE TABLE IF NOT EXISTS edr_upload_gap (
    window_id INTEGER NOT NULL REFERENCES edr_window(id) ON DELETE CASCADE,
    n INTEGER NOT NULL,
    reason TEXT NOT NULL,
    found_unix_s REAL NOT NULL,
    PRIMARY KEY (window_id, n)
);
"""
# bytes per frame of a stored block (storage.blockcodec): 12 uint16 words, one float64 time
_WORD_BYTES = 24
_TIME_BYTES = 8


class EdrUploadQueue:
    """The upload's progress beside an EdrStore (its own connection to the same file)."""

    def __init__(self, store: EdrStore, conn: sqlite3.Connection, blocks_per_chunk: int) -> None:
        if blocks_per_chunk < 1:
            raise ValueError(f"blocks_per_chunk must be >= 1, got {blocks_per_chunk}")
        self.store = store
        self._conn = conn
        self.blocks_per_chunk = blocks_per_chunk

    @classmethod
    def open(cls, store: EdrStore, blocks_per_chunk: int | None = None) -> EdrUploadQueue:
        conn = sqlite3.connect(store.path, check_same_thread=False, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")  # an accepted chunk is never sent again
        conn.execute("PRAGMA foreign_keys=ON")
        conn.executescript(_SCHEMA)
        bpc = blocks_per_chunk or store.settings.upload_blocks_per_chunk
        return cls(store, conn, bpc)

    def close(self) -> None:
        self._conn.close()

    def _plan(self, edr_id: int) -> tuple[int, int, int, bool]:
        """(blocks_per_chunk, blocks, chunks, summary accepted) of a window, fixed at the
        first look."""
        row = self._conn.execute(
            "SELECT blocks_per_chunk, blocks, chunks, summary_accepted_unix_s FROM edr_upload "
            "WHERE window_id=?",
            (edr_id,),
        ).fetchone()
        if row is not None:
            return row[0], row[1], row[2], row[3] is not None
        blocks = self.store.block_count(edr_id)
        chunks = max(1, math.ceil(blocks / self.blocks_per_chunk))
        self._conn.execute(
            "INSERT INTO edr_upload (window_id, blocks_per_chunk, blocks, chunks) "
            "VALUES (?, ?, ?, ?)",
            (edr_id, self.blocks_per_chunk, blocks, chunks),
        )
        return self.blocks_per_chunk, blocks, chunks, False

    def _waiting(self) -> list[int]:
        """Windows to send, oldest first: captured, not acknowledged by the fleet."""
        rows = self._conn.execute(
            "SELECT id FROM edr_window WHERE acknowledged_unix_s IS NULL AND state IN "
            "('complete', 'interrupted') ORDER BY id"
        ).fetchall()
        return [r[0] for r in rows]

    def _accepted_chunks(self, edr_id: int) -> set[int]:
        rows = self._conn.execute(
            "SELECT chunk FROM edr_upload_chunk WHERE window_id=?", (edr_id,)
        ).fetchall()
        return {r[0] for r in rows}

    def next_message(self, vehicle: str) -> tuple[int, int, bytes] | None:
        """(edr_id, part, payload) of the next message, or None when every part of every
        waiting window was accepted (the fleet's acknowledgement is awaited)."""
        for edr_id in self._waiting():
            bpc, blocks, chunks, summary_done = self._plan(edr_id)
            if blocks == 0:
                continue  # nothing was committed (a failed card): nothing to send
            if not summary_done:
                summary = self.store.summary(edr_id)
                return (
                    edr_id,
                    SUMMARY_PART,
                    summary_message(vehicle, edr_id, chunks, blocks, summary),
                )
            done = self._accepted_chunks(edr_id)
            todo = next((c for c in range(chunks) if c not in done), None)
            if todo is None:
                if self._resend_due(edr_id):
                    return self.next_message(vehicle)
                continue
            win = self.store.window(edr_id)
            raw = self._checked(edr_id, todo, self.store.raw_blocks(edr_id, todo * bpc, bpc))
            payload = chunk_message(
                vehicle, edr_id, todo, chunks, win.gyro_range_dps, win.mounting, raw
            )
            return edr_id, todo, payload
        return None

    def _checked(self, edr_id: int, chunk: int, raw: list[RawBlock]) -> list[RawBlock | Gap]:
        """The chunk's blocks, a corrupt one replaced by its gap (n, reason): recorded,
        counted and logged the first time it is found."""
        out: list[RawBlock | Gap] = []
        for block in raw:
            n, phase, n_frames, crc, words, t_s = block
            if len(words) != n_frames * _WORD_BYTES or len(t_s) != n_frames * _TIME_BYTES:
                reason = "bad_size"
            elif block_crc32(words, t_s) != crc & 0xFFFFFFFF:
                reason = "bad_crc"
            else:
                out.append(block)
                continue
            out.append((n, reason))
            new = self._conn.execute(
                "INSERT OR IGNORE INTO edr_upload_gap VALUES (?, ?, ?, ?)",
                (edr_id, n, reason, time.time()),
            ).rowcount
            if new:
                log.warning(
                    "edr.block_corrupt",
                    edr_id=edr_id,
                    block=n,
                    phase=phase,
                    chunk=chunk,
                    reason=reason,
                    n_frames=n_frames,
                    stored_crc32=f"{crc & 0xFFFFFFFF:08x}",
                    actual_crc32=f"{block_crc32(words, t_s):08x}",
                )
        return out

    def _resend_due(self, edr_id: int) -> bool:
        """Every part is on the broker and the fleet's acknowledgement has not come for
        `upload_resend_after_s` (a part the fleet refused, a command the broker dropped):
        the window's progress starts over, so that it goes again (the fleet stores each
        part once). True when it did."""
        (since,) = self._conn.execute(
            "SELECT all_accepted_unix_s FROM edr_upload WHERE window_id=?", (edr_id,)
        ).fetchone()
        now = time.time()
        if since is None:
            self._conn.execute(
                "UPDATE edr_upload SET all_accepted_unix_s=? WHERE window_id=?", (now, edr_id)
            )
            return False
        if now - since < self.store.settings.upload_resend_after_s:
            return False
        c = self._conn
        c.execute("BEGIN IMMEDIATE")  # one transaction: never half reset
        try:
            c.execute("DELETE FROM edr_upload_chunk WHERE window_id=?", (edr_id,))
            c.execute(
                "UPDATE edr_upload SET summary_accepted_unix_s=NULL, all_accepted_unix_s=NULL, "
                "resends=resends+1 WHERE window_id=?",
                (edr_id,),
            )
            c.execute("COMMIT")
        except BaseException:
            c.execute("ROLLBACK")
            raise
        log.warning("edr.upload_again", edr_id=edr_id, unacknowledged_for_s=round(now - since))
        return True

    def accepted(self, edr_id: int, part: int) -> None:
        """The broker acknowledged this part (part -1: the summary)."""
        now = time.time()
        if part == SUMMARY_PART:
            self._conn.execute(
                "UPDATE edr_upload SET summary_accepted_unix_s=? WHERE window_id=?", (now, edr_id)
            )
        else:
            self._conn.execute(
                "INSERT OR IGNORE INTO edr_upload_chunk VALUES (?, ?, ?)", (edr_id, part, now)
            )

    def acknowledge(self, edr_id: int) -> str:
        """The fleet has every chunk: "acknowledged" (the window may now make room for a
        new one), "already" (a repeated command) or "unknown" (no such window here)."""
        try:
            win = self.store.window(edr_id)
        except KeyError:
            return "unknown"
        if win.acknowledged:
            return "already"
        self.store.acknowledge(edr_id)
        log.info("edr.acknowledged", edr_id=edr_id)
        return "acknowledged"

    def window_progress(self) -> dict[int, dict[str, Any]]:
        return window_progress(self._conn)

    def progress(self) -> dict[str, int]:
        """For the status: windows not acknowledged by the fleet, those whose every part the
        broker has (awaiting the fleet's acknowledgement), chunks accepted and in all."""
        waiting = self._waiting()
        per = self.window_progress()
        sent = total = awaiting = 0
        for edr_id in waiting:
            p = per.get(edr_id)
            if p is None:  # not begun: the chunks it will take
                total += max(1, math.ceil(self.store.block_count(edr_id) / self.blocks_per_chunk))
                continue
            sent += p["chunks_sent"]
            total += p["chunks"]
            if p["summary_sent"] and p["chunks_sent"] >= p["chunks"]:
                awaiting += 1
        (corrupt,) = self._conn.execute("SELECT COUNT(*) FROM edr_upload_gap").fetchone()
        return {
            "windows_pending": len(waiting),
            "windows_awaiting_ack": awaiting,
            "chunks_sent": sent,
            "chunks_total": total,
            "blocks_corrupt": corrupt,
        }


def window_progress(conn: sqlite3.Connection) -> dict[int, dict[str, Any]]:
    """Per window whose upload began: summary sent, chunks accepted and in all, blocks found
    corrupt (sent as gaps). Empty for a file no upload ever touched (read-only readers:
    `gyrogate edr list`)."""
    tables = {
        r[0]
        for r in conn.execute(
            "SELECT name FROM sqlite_master WHERE type='table' AND name LIKE 'edr_upload%'"
        )
    }
    if "edr_upload" not in tables:
        return {}
    corrupt: dict[int, int] = {}
    if "edr_upload_gap" in tables:  # a file of an upload that predates gaps has none
        corrupt = dict(
            conn.execute("SELECT window_id, COUNT(*) FROM edr_upload_gap GROUP BY window_id")
        )
    out: dict[int, dict[str, Any]] = {}
    rows = conn.execute(
        "SELECT u.window_id, u.chunks, u.summary_accepted_unix_s, "
        "(SELECT COUNT(*) FROM edr_upload_chunk c WHERE c.window_id = u.window_id) "
        "FROM edr_upload u"
    ).fetchall()
    for edr_id, chunks, summary_at, sent in rows:
        out[edr_id] = {
            "summary_sent": summary_at is not None,
            "chunks_sent": sent,
            "chunks": chunks,
            "blocks_corrupt": corrupt.get(edr_id, 0),
        }
    return out
