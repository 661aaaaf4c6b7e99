"""The storage writer: everything the daemon stores, through the one storage thread.

Blocks are queued for the storage thread (one transaction each; at most
MAX_STORAGE_BACKLOG waiting, then counted as not stored while estimation goes on); heading
records are written in order by run(), and a record whose write fails waits in memory (at
most MAX_UNSTORED_RECORDS, oldest dropped first and counted) to be written before the next
one; fixes are queued as they come. A stored record is offered to the uplink and gpsd.
"""

from __future__ import annotations

import asyncio
import threading
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from gyrogate.daemon.stopping import StopStep
from gyrogate.daemon.supervisor import until_end
from gyrogate.daemon.threads import GuardedStore
from gyrogate.log import get_logger
from gyrogate.records import GpsFix, HeadingRecord
from gyrogate.storage import BlockStore, StorageError
from gyrogate.storage.recording import database_path

if TYPE_CHECKING:
    from gyrogate.daemon.acquisition import RawBlock
    from gyrogate.daemon.service import GatewayService
    from gyrogate.daemon.service_settings import ServiceSettings

log = get_logger("gyrogate.daemon")

_T = TypeVar("_T")

MAX_STORAGE_BACKLOG = 4096  # blocks (~11 min at 240 Hz) queued for a stuck storage thread
MAX_UNSTORED_RECORDS = 3600  # heading records kept in memory while writes fail (1 h at 1 s)
STOP_STEP_TIMEOUT_S = 2.0
# Filesystem slack on top of a file's size, for a write-and-rename beside the database.
FILE_SLACK_BYTES = 8192


class CallOnce(Generic[_T]):
    """A call queued for the storage thread that can be called off until it starts: a
    record whose write never started may be tried again without being stored twice."""

    def __init__(self, fn: Callable[..., _T], *args: object) -> None:
        self._fn, self._args = fn, args
        self._lock = threading.Lock()
        self._state = "queued"

    def __call__(self) -> _T:
        with self._lock:
            if self._state == "called_off":
                raise StorageError("called off before it started")
            self._state = "running"
        return self._fn(*self._args)

    def call_off(self) -> bool:
        """True when it had not started (and now never will); False when it ran or runs."""
        with self._lock:
            if self._state == "queued":
                self._state = "called_off"
            return self._state == "called_off"


class StorageWriter:
    name = "storage"
    essential = True

    def __init__(self, host: GatewayService, last_seq: int | None) -> None:
        self.host = host
        self.records: asyncio.Queue[HeadingRecord | None] = asyncio.Queue()
        self.last_seq = last_seq
        self.backlog = 0
        self.dropped = 0
        self.pending_blocks: set[asyncio.Future[int]] = set()
        self.records_written = 0
        self.records_failed = 0
        self.records_lost = 0
        # Records whose write failed, oldest first, tried again before the next one.
        self.unstored: deque[HeadingRecord] = deque(maxlen=MAX_UNSTORED_RECORDS)
        self.outbox = 0
        self.parked: tuple[int, list[tuple[str, int]]] = (0, [])
        self.size: dict[str, Any] = {}
        self._recoveries_seen = 0

    async def open(self, options: dict[str, Any]) -> None:
        """The host's BlockStore, opened on the storage thread (options: extra
        BlockStore.open arguments). A corrupt card must not stop the recording (nor loop
        under Restart=): the file is set aside and a new database started, at open and
        while running."""
        h = self.host
        opts = {"max_bytes": h.settings.storage.max_bytes, "on_corrupt": "recover", **options}
        path = database_path(h.data_dir)
        store = await h.in_storage(lambda: BlockStore.open(path, **opts), timeout_s=30.0)
        h.store_guard = GuardedStore(store)  # kept after the close: what the check counted
        h.store = h.store_guard.as_store()
        self.last_seq = h.store.next_block_seq - 1

    async def _close_store(self, _budget_s: float) -> None:
        h = self.host
        if h.store is None:
            return
        store, h.store = h.store, None
        try:
            await h.in_storage(store.close, timeout_s=STOP_STEP_TIMEOUT_S, keep_s=0.3)
        except (StorageError, OSError, TimeoutError) as exc:
            log.warning("storage.close_failed", error=repr(exc))

    # -- blocks and fixes -----------------------------------------------------------

    def store_block(self, block: RawBlock) -> None:
        h = self.host
        if self.backlog >= MAX_STORAGE_BACKLOG:
            self.dropped += 1
            if self.dropped == 1:
                h.error("storage thread behind: blocks not stored")
                log.error("storage.backlog_full", backlog=self.backlog)
            return
        self.backlog += 1
        fut = h.storage.submit(h.opened_store.append_block, block.words, block.t_unix_s)
        self.pending_blocks.add(fut)
        fut.add_done_callback(self._block_stored)

    def _block_stored(self, fut: asyncio.Future[int]) -> None:
        self.backlog -= 1
        self.pending_blocks.discard(fut)
        if fut.cancelled():
            return
        exc = fut.exception()
        limiter = self.host.limiter
        if exc is None:
            self.last_seq = fut.result()
            if self.dropped:
                limiter.resolve("storage.block_failed")
            return
        self.dropped += 1
        if limiter.log("error", "storage.block_failed", error=str(exc), note="estimation goes on"):
            self.host.error(f"block not stored: {exc}")

    def store_fix(self, fix: GpsFix) -> None:
        h = self.host
        h.storage.submit(h.opened_store.add_fixes, [fix]).add_done_callback(self._fix_stored)

    def _fix_stored(self, fut: asyncio.Future[int]) -> None:
        if not fut.cancelled() and fut.exception() is not None:
            self.host.error(f"fix not stored: {fut.exception()}")

    # -- records --------------------------------------------------------------------

    async def run(self) -> None:
        h = self.host
        async for rec in until_end(self.records, lambda: h.stopping and h.acq is None, 0.5):
            await self.write_record(rec)

    async def write_record(self, rec: HeadingRecord | None) -> None:
        """Store `rec` (None: only retry), after the records still waiting from failed
        writes, in order: a record not written (a full, busy or corrupt database, a storage
        thread behind) waits in memory and is tried again with the next one."""
        h = self.host
        if rec is not None:
            if len(self.unstored) == self.unstored.maxlen:
                self.records_lost += 1
                log.error("storage.record_lost", t_unix_s=self.unstored[0].t_unix_s)
            self.unstored.append(rec)
        while self.unstored:
            job = CallOnce(h.opened_store.add_heading_record, self.unstored[0])
            try:
                stored = await h.in_storage(job)
            except (StorageError, TimeoutError) as exc:
                if isinstance(exc, TimeoutError) and not job.call_off():
                    # Already being written: it lands in the outbox (and the uplink's pump
                    # finds it there) even though it came too late for this wait.
                    self.unstored.popleft()
                self.records_failed += 1
                if h.limiter.log("error", "storage.record_failed", error=repr(exc)):
                    h.error(f"heading record not stored: {exc!r}")
                return
            self.unstored.popleft()
            self.records_written += 1
            self.outbox += 1
            if h.uplink_output is not None:
                h.uplink_output.offer(stored)
            if h.gpsd is not None:
                h.gpsd.publish(heading=stored)
            if self.records_failed:
                h.limiter.resolve("storage.record_failed")

    def stop_steps(self) -> list[StopStep]:
        # its waits are bounded by the stop deadline themselves (StorageExecutor.call)
        return [
            StopStep("commit", lambda _budget_s: self.finish(), timeout_s=0.0),
            StopStep("release", self._close_store, timeout_s=STOP_STEP_TIMEOUT_S),
        ]

    async def finish(self) -> None:
        """At the stop: the records still waiting, then everything queued committed."""
        h = self.host
        if self.unstored and h.store is not None:
            await self.write_record(None)
        if self.unstored:
            self.records_lost += len(self.unstored)
            log.error(
                "storage.records_not_stored_at_stop",
                records=len(self.unstored),
                t_first_unix_s=self.unstored[0].t_unix_s,
                t_last_unix_s=self.unstored[-1].t_unix_s,
            )
        if h.store is not None:
            await self._wait_backlog()

    async def _wait_backlog(self) -> None:
        """Wait until everything queued for the storage thread is committed, or until the
        stop deadline says no more: blocks still waiting then are not stored (counted and
        logged), so that the records queued behind them and the stop keep their time."""
        try:
            await self.host.in_storage(lambda: None, timeout_s=STOP_STEP_TIMEOUT_S * 3)
            return
        except TimeoutError:
            pass
        dropped = [f for f in self.pending_blocks if f.cancel()]
        self.dropped += len(dropped)
        self.host.error(f"stopping: {len(dropped)} queued blocks not stored")
        log.error(
            "storage.not_stored_at_stop",
            blocks=len(dropped),
            still_writing=len(self.pending_blocks) - len(dropped),
            note="the storage thread was behind at the stop deadline",
        )

    # -- room and status ------------------------------------------------------------

    def keep_room_for(self, name: str, path: Path) -> None:
        """Tell the store how much room a file of ours beside the database needs to be
        replaced (a write and a rename), so that retention leaves it free: otherwise the
        database grows into the last free byte and the state and status writes fail."""
        h = self.host
        store = h.store
        if store is None:
            return
        try:
            same_fs = path.stat().st_dev == h.data_dir.stat().st_dev
            nbytes = path.stat().st_size + FILE_SLACK_BYTES if same_fs else 0
        except OSError:
            return
        # On the storage thread like every other store call; nothing waits for it.
        h.storage.submit(store.keep_free_for, name, nbytes).add_done_callback(self._room_kept)

    def _room_kept(self, fut: asyncio.Future[None]) -> None:
        if not fut.cancelled() and fut.exception() is not None:
            log.warning("storage.keep_free_failed", error=str(fut.exception()))

    async def refresh(self) -> None:
        """Sizes, outbox and recoveries from the store, for status (on the storage thread)."""
        h = self.host
        if h.store is None:
            return
        try:
            self.size, self.outbox, self.parked = await h.in_storage(self._snapshot, timeout_s=2.0)
        except (StorageError, TimeoutError) as exc:
            log.debug("storage.snapshot_failed", error=str(exc))
        for r in self.size.get("recoveries", [])[self._recoveries_seen :]:
            h.error(f"database corrupt, set aside as {r['set_aside']}: {r['reason']}")
            self._recoveries_seen += 1

    def _snapshot(self) -> tuple[dict[str, Any], int, tuple[int, list[tuple[str, int]]]]:
        store = self.host.opened_store
        size = store.size()
        budget, reason = store.budget_bytes(size)
        ss = store.stats
        return (
            {
                "db_file_bytes": size.db_file_bytes,
                "wal_bytes": size.wal_bytes,
                "used_bytes": size.used_bytes,
                "budget_bytes": budget,
                "budget_reason": reason,
                "blocks_written": ss.blocks_written,
                "blocks_evicted": ss.blocks_evicted,
                "records_evicted": ss.records_evicted,
                "full_events": ss.full_events,
                "corrupt_blocks": ss.corrupt_blocks,
                "recoveries": list(ss.recoveries),
                "last_error": ss.last_error,
                "last_error_s": ss.last_error_s,
            },
            store.outbox_count(),
            store.outbox_parked(),
        )

    def status(self) -> dict[str, Any]:
        return {"storage": self.storage_status(), "outbox": self.outbox_status()}

    def storage_status(self) -> dict[str, Any]:
        h = self.host
        storage = dict(self.size)
        storage.update(
            backlog_blocks=self.backlog,
            not_stored_blocks=self.dropped,
            last_seq=self.last_seq,
            max_bytes=h.store.max_bytes if h.store else h.settings.storage.max_bytes,
        )
        return storage

    def outbox_status(self) -> dict[str, Any]:
        return {
            "backlog": self.outbox,
            "records_written": self.records_written,
            # refused (by the fleet, or by its rules before sending): kept, not sent
            "parked": self.parked[0],
            "parked_reasons": [{"reason": r, "records": n} for r, n in self.parked[1]],
            "records_failed": self.records_failed,
            "records_waiting": len(self.unstored),
            "records_lost": self.records_lost,
        }

    def apply(self, settings: ServiceSettings) -> bool:
        if self.host.store is not None:
            self.host.store.max_bytes = settings.storage.max_bytes
        return settings.storage.data_dir != self.host.settings.storage.data_dir
