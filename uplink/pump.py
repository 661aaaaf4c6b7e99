"""Store-and-forward: the outbox to a publisher, live records first, the backlog behind them.

The outbox (storage.BlockStore) is the only truth: a record is deleted from it when its batch
was acknowledged (PUBACK, HTTP 2xx) and the server did not refuse it, parked when the server
refused it for good (the whole batch, or that record inside an accepted batch: the fleet's
HTTP answer lists them with reasons), and left in place otherwise. Restarting therefore
resumes exactly where the acknowledgements stopped.

A record the fleet would refuse is never sent: each one is checked against the fleet's own
rules (gyrogate.record_rules, with the publisher's vehicle as the topic's) before it goes
into a batch, and parked with the reason when it fails. Over MQTT this is the only place it
can be caught: the broker's PUBACK says nothing about what the fleet makes of the message.
Parked records stay in the outbox (counted in status with their reasons) until
`outbox_unpark` puts them back in line.

Live records are those `offer`ed by the daemon as they are stored, younger than `live_s`:
each round sends them first, batched within `batch_max_bytes`. The backlog (outbox_peek,
oldest first) fills what is left of the in-flight window (`window_bytes` of payload sent and
not yet acknowledged), so a live record never queues behind more than a window of backlog on
the slow link; live batches may go over the window by one batch. A record is never in flight
twice: it is sent again only after its batch failed (no acknowledgement), which is the one case
where the server can see it twice (the fleet side deduplicates on (vehicle, seq)).

Driving events (storage.event_outbox, `events`) go before both: each round first starts the
next event batch (`next_batch`, checked there with the fleet's event rules) when none is in
flight and the publisher sends events (`send_events`); the ids leave the event outbox only
once it is acknowledged, a batch the server refuses is parked with its reason, a failure
leaves them for the next round after the retry backoff.

The event data recorder's windows (storage.edr_upload, `edr`) go through a publisher that
sends them (`send_edr`), one message in flight at a time: a window's summary right after
the events, before the heading records; its raw chunks only while their share of the payload
bytes stays within `edr_share` of what the heading records took (a credit each record batch
earns and each chunk spends), or when the heading records have nothing to send, so after
the summary a crash's 80 kB holds a live record back by about one chunk at most. A part leaves the
queue (`accepted`, durable) once the broker acknowledged it; a failure sends it again after
the retry backoff.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import sqlite3
import time
from collections import Counter
from collections.abc import Awaitable, Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, TypeVarTuple

from gyrogate.backoff import Backoff
from gyrogate.log import get_logger
from gyrogate.record_rules import RecordInvalid, check_record
from gyrogate.records import HeadingRecord
from gyrogate.uplink.settings import PumpSettings
from gyrogate.uplink.wire import (
    Publisher,
    PublishError,
    PublishRejected,
    encode_batch,
    encode_wire,
)

log = get_logger(__name__)

Key = tuple[str, int]
REFUSAL_LOG_INTERVAL_S = 60.0  # one log line per refusal reason per this long, at most
LIVE_RECORD_BYTES = 340  # about one record's JSON: how many live records fill a batch


_T = TypeVar("_T")
_Ts = TypeVarTuple("_Ts")


class InStorage(Protocol):
    """Runs an outbox call where the store lives (asyncio.to_thread, the daemon's storage
    thread) and returns its result."""

    def __call__(self, fn: Callable[[*_Ts], _T], /, *args: *_Ts) -> Awaitable[_T]: ...


class OutboxItem(Protocol):
    """What the pump reads of an outbox entry (storage.models.OutboxEntry)."""

    @property
    def record(self) -> HeadingRecord: ...


class EventQueue(Protocol):
    """What the pump needs of storage.event_outbox.EventOutbox."""

    def next_batch(
        self, expected_vehicle: str | None = None, max_bytes: int = 16384, limit: int = 100
    ) -> tuple[list[int], bytes]: ...
    def ack(self, ids: Iterable[int]) -> int: ...
    def park(self, event_id: int, reason: str) -> None: ...


class EdrQueue(Protocol):
    """What the pump needs of storage.edr_upload.EdrUploadQueue."""

    def next_message(self, vehicle: str) -> tuple[int, int, bytes] | None: ...
    def accepted(self, edr_id: int, part: int) -> None: ...
    def progress(self) -> dict[str, int]: ...


class Outbox(Protocol):
    """What the pump needs of storage.BlockStore."""

    def outbox_peek(
        self, limit: int = 100, *, include_parked: bool = False
    ) -> Sequence[OutboxItem]: ...
    def outbox_ack(self, keys: Iterable[Key]) -> int: ...
    def outbox_attempted(self, keys: Iterable[Key], error: str | None = None) -> int: ...
    def outbox_park(self, keys: Iterable[Key], reason: str) -> int: ...


@dataclass(slots=True)
class PumpStats:
    batches_sent: int = 0
    batches_acked: int = 0
    batches_failed: int = 0
    batches_parked: int = 0
    records_sent: int = 0
    records_acked: int = 0
    records_resent: int = 0
    records_parked: int = 0  # by the server, or before sending (records_invalid)
    records_invalid: int = 0  # failed the fleet's rules here: parked, never sent
    live_sent: int = 0
    backlog_sent: int = 0
    payload_bytes_sent: int = 0
    events_sent: int = 0
    events_acked: int = 0
    events_parked: int = 0  # refused by the server (the event outbox parks the invalid ones)
    event_batches_failed: int = 0
    edr_summaries_acked: int = 0
    edr_chunks_acked: int = 0
    edr_bytes_sent: int = 0
    edr_failed: int = 0


class Pump:
    """Moves records from `outbox` to `publisher` until cancelled (run()).

    now_s: the clock that ages live records (s), default time.monotonic; a simulation passes
        its own clock so that an accelerated outage ages them as a real one would.
    in_storage: runs an outbox call where the store lives (`await in_storage(fn, *args)`);
        the daemon passes its storage thread's, the default is a worker thread.
    """

    def __init__(
        self,
        outbox: Outbox,
        publisher: Publisher,
        settings: PumpSettings | None = None,
        *,
        now_s: Callable[[], float] = time.monotonic,
        in_storage: InStorage = asyncio.to_thread,
        events: EventQueue | None = None,
        edr: EdrQueue | None = None,
    ) -> None:
        self.now_s = now_s
        self.edr = edr if hasattr(publisher, "send_edr") else None
        self._edr_in_flight = False
        self._edr_next: tuple[int, int, bytes] | None = None
        self._edr_look_at = 0.0  # loop time of the next look for a window to send
        self._edr_credit = 0.0  # payload bytes a raw chunk may take (edr_share)
        self.edr_progress: dict[str, int] = {}
        self.outbox = outbox
        self.events = events if hasattr(publisher, "send_events") else None
        self._event_in_flight = False
        self._in_storage = in_storage
        self.publisher = publisher
        self.settings = settings or PumpSettings()
        self.stats = PumpStats()
        self._live: collections.deque[tuple[float, HeadingRecord]] = collections.deque(maxlen=4096)
        self._in_flight: dict[Key, int] = {}  # key -> payload bytes of its share
        self._in_flight_bytes = 0
        self._ever_sent: set[Key] = set()  # sent and not acknowledged yet
        # Acknowledged or parked lately: an outbox peek that ran while their delivery ended
        # still lists them, and a record offered after the backlog pass already took it
        # (stored, then offered) must not go a second time either.
        self._recent_done: collections.OrderedDict[Key, None] = collections.OrderedDict()
        self._wake = asyncio.Event()
        self._failure: BaseException | None = None  # a delivery ended by an unexpected error
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._retry_at = 0.0
        self._retry_backoff = Backoff(self.settings.retry_initial_s, self.settings.retry_max_s)
        self.backlog_empty_since: float | None = None
        self.last_error: str | None = None
        # The MQTT topic's vehicle: the fleet refuses a record of another one under it.
        self.expected_vehicle: str | None = getattr(publisher, "vehicle", None)
        self._invalid: list[tuple[Key, str]] = []  # found while batching, to park
        self.parked_reasons: Counter[str] = Counter()  # reason code -> records, since start
        self.last_park_reason: str | None = None
        self._refusal_logged: dict[str, tuple[float, int]] = {}  # code -> (mono s, suppressed)
        self.unbatched_until_unix_s = 0.0  # live tracking: no batch age until then (Unix s)

    # --- inputs -------------------------------------------------------------------------

    def offer(self, record: HeadingRecord) -> None:
        """A record just stored in the outbox (with its seq): send it live. Thread-safe."""
        if record.seq is None:
            raise ValueError("offer() needs the stored record (with its seq)")
        item = (self.now_s(), record)
        loop = self._loop
        if loop is None:
            self._live.append(item)
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._live.append(item)
            self._wake.set()
        else:
            loop.call_soon_threadsafe(self._offer_in_loop, item)

    def _offer_in_loop(self, item: tuple[float, HeadingRecord]) -> None:
        self._live.append(item)
        self._wake.set()

    def status(self) -> dict[str, Any]:
        s = self.stats
        return {
            "in_flight_records": len(self._in_flight),
            "in_flight_bytes": self._in_flight_bytes,
            "live_queued": len(self._live),
            "batches_sent": s.batches_sent,
            "batches_acked": s.batches_acked,
            "batches_failed": s.batches_failed,
            "records_acked": s.records_acked,
            "records_resent": s.records_resent,
            "records_parked": s.records_parked,
            "records_invalid": s.records_invalid,
            "parked_reasons": dict(self.parked_reasons),
            "last_park_reason": self.last_park_reason,
            "live_sent": s.live_sent,
            "backlog_sent": s.backlog_sent,
            "events_sent": s.events_sent,
            "events_acked": s.events_acked,
            "events_parked": s.events_parked,
            "event_batches_failed": s.event_batches_failed,
            "edr": {
                **self.edr_progress,
                "summaries_acked": s.edr_summaries_acked,
                "chunks_acked": s.edr_chunks_acked,
                "bytes_sent": s.edr_bytes_sent,
                "failed": s.edr_failed,
                "in_flight": self._edr_in_flight,
            },
            "last_error": self.last_error,
        }

    # --- the loop -----------------------------------------------------------------------

    async def run(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._failure = None
        try:
            was_ready = False
            while True:
                if self._failure is not None:
                    raise self._failure
                sent = False
                ready = self.publisher.ready()
                if ready and not was_ready:
                    # A fresh connection: the failures behind the backoff are history.
                    self._retry_at = 0.0
                    self._retry_backoff.reset()
                was_ready = ready
                if ready and self._loop.time() >= self._retry_at:
                    sent = await self._round()
                if not sent:
                    self._wake.clear()
                    wait = self.settings.idle_s
                    if self._retry_at > self._loop.time():
                        wait = min(wait, self._retry_at - self._loop.time())
                    wait = min(wait, self._live_wait_s())
                    # asyncio.timeout, not wait_for: Python 3.11's wait_for can swallow a
                    # cancellation that lands as the event is set, and the pump never ends.
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(max(wait, 0.001)):
                            await self._wake.wait()
        finally:
            tasks = list(self._tasks)
            for t in tasks:
                t.cancel()
            # their outcome is known (cancelled, or _failure): only their end is awaited
            await asyncio.gather(*tasks, return_exceptions=True)
            # A delivery cancelled before it began never ran its own bookkeeping: nothing is
            # in flight any more, and a pump started again sends those records anew.
            self._in_flight.clear()
            self._in_flight_bytes = 0

    async def _round(self) -> bool:
        """Start at most one batch; True if one was started."""
        if self.events is not None and not self._event_in_flight:
            try:
                ids, payload = await self._in_storage(
                    self.events.next_batch, self.expected_vehicle, self.settings.batch_max_bytes
                )
            except (sqlite3.Error, TimeoutError) as exc:
                # the recorder's file failing must not hold up the heading records
                ids, payload = [], b""
                if self.last_error != f"event outbox: {exc}":  # once per distinct error
                    log.warning("uplink.event_outbox_failed", error=str(exc))
                self.last_error = f"event outbox: {exc}"
            if ids:
                self._event_in_flight = True
                self.stats.events_sent += len(ids)
                self._spawn(self._deliver_events(ids, payload))
                return True
        if await self._edr_round(records_idle=False):
            return True
        s = self.settings
        budget = s.batch_max_bytes
        now = self.now_s()
        while self._live and (
            now - self._live[0][0] > s.live_s or self._already_sent(self._live[0][1].key)
        ):
            self._live.popleft()  # too old for live: the backlog pass will take it
        if self._live and self._in_flight_bytes < s.window_bytes + budget and self._live_due(now):
            batch = self._take_live(budget)
            await self._park_invalid()
            if batch:
                self._start(batch, live=True)
                return True
        if self._in_flight_bytes >= s.window_bytes:
            return False
        room = min(budget, s.window_bytes - self._in_flight_bytes)
        limit = len(self._in_flight) + len(self._live) + 64
        entries: Sequence[OutboxItem] = await self._in_storage(self.outbox.outbox_peek, limit)
        live_keys = {r.key for _, r in self._live}
        batch = []
        size = 2
        for entry in entries:
            rec = entry.record
            if self._busy_or_done(rec.key) or rec.key in live_keys:
                continue
            if len(batch) >= self.publisher.max_records:
                break
            enc = self._encode_valid(rec)
            if enc is None:
                continue
            # over the room: stop, except for a first record when nothing is in flight
            if size + len(enc) + 1 > room and (batch or self._in_flight):
                break
            batch.append((rec, enc))
            size += len(enc) + 1
        await self._park_invalid()
        if not batch:
            if self.backlog_empty_since is None:
                self.backlog_empty_since = time.time()
            # nothing of the heading records waits: the recorder's chunks may use the link
            return await self._edr_round(records_idle=not self._live)
        self.backlog_empty_since = None
        self._start(batch, live=False)
        return True

    # --- live batching by age (PumpSettings.max_batch_age_s) --------------------------

    def _live_due(self, now: float) -> bool:
        """The live records go now: the oldest has waited max_batch_age_s, or enough wait to
        fill a batch (in JSON bytes, as the batch is budgeted)."""
        s = self.settings
        if s.max_batch_age_s <= 0 or now - self._live[0][0] >= s.max_batch_age_s:
            return True
        if time.time() < self.unbatched_until_unix_s:
            return True  # live tracking (uplink.commands): each record at once
        full = min(self.publisher.max_records, max(1, s.batch_max_bytes // LIVE_RECORD_BYTES))
        return len(self._live) >= full

    def _live_wait_s(self) -> float:
        """How long until the oldest held live record is due (inf: none held)."""
        if not self._live or self.settings.max_batch_age_s <= 0:
            return float("inf")
        if time.time() < self.unbatched_until_unix_s:
            return float("inf")  # nothing is held: an offer wakes the loop
        return max(0.0, self._live[0][0] + self.settings.max_batch_age_s - self.now_s())

    def _done(self, keys: list[Key]) -> None:
        for k in keys:
            self._recent_done[k] = None
        while len(self._recent_done) > 8192:
            self._recent_done.popitem(last=False)

    def _busy_or_done(self, key: Key) -> bool:
        return key in self._in_flight or key in self._recent_done

    def _already_sent(self, key: Key) -> bool:
        # a live record whose batch failed goes again with the backlog, in seq order
        return self._busy_or_done(key) or key in self._ever_sent

    def _take_live(self, budget: int) -> list[tuple[HeadingRecord, bytes]]:
        batch: list[tuple[HeadingRecord, bytes]] = []
        size = 2
        while self._live and len(batch) < self.publisher.max_records:
            rec = self._live[0][1]
            if self._already_sent(rec.key):
                self._live.popleft()
                continue
            enc = self._encode_valid(rec)
            if enc is None:
                self._live.popleft()
                continue
            if batch and size + len(enc) + 1 > budget:
                break
            self._live.popleft()
            batch.append((rec, enc))
            size += len(enc) + 1
        return batch

    def _encode_valid(self, rec: HeadingRecord) -> bytes | None:
        """The record's wire JSON, or None when the fleet would refuse it (set aside for
        _park_invalid, and marked done so that it is not taken again meanwhile)."""
        wire = rec.to_wire()
        try:
            check_record(wire, expected_vehicle=self.expected_vehicle)
        except RecordInvalid as exc:
            self._invalid.append((rec.key, str(exc)))
            self._done([rec.key])
            return None
        return encode_wire(wire)

    async def _park_invalid(self) -> None:
        if not self._invalid:
            return
        invalid, self._invalid = self._invalid, []
        self.stats.records_invalid += len(invalid)
        await self._park(dict(invalid), source="gateway check")

    async def _park(self, reasons: dict[Key, str], source: str) -> None:
        """Park records with their reasons (one outbox write per reason), count and log."""
        by_reason: dict[str, list[Key]] = {}
        for key, reason in reasons.items():
            by_reason.setdefault(reason[:200], []).append(key)
        for reason, keys in by_reason.items():
            code = reason.split(":", 1)[0].strip() or "refused"
            self.stats.records_parked += len(keys)
            self.parked_reasons[code] += len(keys)
            self.last_park_reason = reason
            self._log_refusal(code, reason, keys, source)
            await self._store(self.outbox.outbox_park, keys, reason)
            self._ever_sent.difference_update(keys)
            self._done(keys)

    def _log_refusal(self, code: str, reason: str, keys: list[Key], source: str) -> None:
        # A vehicle whose every record is refused must not flood the log: one line per
        # reason code per interval, saying how many went unlogged since.
        now = time.monotonic()
        last, suppressed = self._refusal_logged.get(code, (-float("inf"), 0))
        if now - last < REFUSAL_LOG_INTERVAL_S:
            self._refusal_logged[code] = (last, suppressed + len(keys))
            return
        self._refusal_logged[code] = (now, 0)
        log.warning(
            "uplink.parked",
            records=len(keys),
            first=keys[0],
            reason=reason,
            by=source,
            unlogged_since_last=suppressed,
        )

    def _start(self, batch: list[tuple[HeadingRecord, bytes]], live: bool) -> None:
        payload = encode_batch([enc for _, enc in batch])
        share, extra = divmod(len(payload), len(batch))
        for n, (rec, _) in enumerate(batch):
            self._in_flight[rec.key] = share + (extra if n == 0 else 0)
            self._in_flight_bytes += self._in_flight[rec.key]
            if rec.key in self._ever_sent:
                self.stats.records_resent += 1
            self._ever_sent.add(rec.key)
        self.stats.batches_sent += 1
        self.stats.records_sent += len(batch)
        self.stats.payload_bytes_sent += len(payload)
        if self.edr is not None:
            f = self.settings.edr_share
            # Little saved up (8 kB, a few chunks): after a long run of records the chunks
            # do not take the link for long in one go.
            cap = float(max(self.settings.batch_max_bytes, 8192))
            self._edr_credit = min(self._edr_credit + len(payload) * f / (1 - f), cap)
        if live:
            self.stats.live_sent += len(batch)
        else:
            self.stats.backlog_sent += len(batch)
        self._spawn(self._deliver([r for r, _ in batch], payload))

    def _spawn(self, delivery: Awaitable[None]) -> None:
        task = asyncio.ensure_future(delivery)
        self._tasks.add(task)
        task.add_done_callback(self._delivered)

    def _delivered(self, task: asyncio.Task[None]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None and self._failure is None:
            # Not a failed send (those _deliver counts and retries): a bug. run() raises it
            # so that whoever runs the pump sees it and starts it again.
            self._failure = task.exception()
            self._wake.set()

    async def _deliver(self, records: list[HeadingRecord], payload: bytes) -> None:
        keys = [r.key for r in records]
        try:
            refused = await self.publisher.send(records, payload)
        except PublishRejected as exc:
            self.stats.batches_parked += 1
            self.last_error = str(exc)
            await self._park(
                {k: exc.reasons.get(i) or str(exc) for i, k in enumerate(keys)}, source="server"
            )
        except (PublishError, OSError, TimeoutError) as exc:
            self.stats.batches_failed += 1
            self.last_error = str(exc)
            loop = asyncio.get_running_loop()
            self._retry_at = loop.time() + self._retry_backoff.next_delay_s()
            await self._store(self.outbox.outbox_attempted, keys, str(exc)[:200])
        else:
            # Refused inside an accepted batch: parked with the server's reason, never
            # deleted as delivered.
            parked = {keys[i]: r for i, r in (refused or {}).items() if 0 <= i < len(keys)}
            accepted = [k for k in keys if k not in parked]
            self.stats.batches_acked += 1
            self.stats.records_acked += len(accepted)
            self._retry_backoff.reset()
            if parked:
                await self._park(parked, source="server")
            await self._store(self.outbox.outbox_ack, accepted)
            self._ever_sent.difference_update(accepted)
            self._done(accepted)
        finally:
            for k in keys:
                self._in_flight_bytes -= self._in_flight.pop(k, 0)
            self._wake.set()

    async def _deliver_events(self, ids: list[int], payload: bytes) -> None:
        # In flight until acked or parked in the file: the next round's next_batch must not
        # take the same ids again.
        try:
            await self._send_events(ids, payload)
        finally:
            self._event_in_flight = False
            self._wake.set()

    async def _send_events(self, ids: list[int], payload: bytes) -> None:
        assert self.events is not None
        events = self.events
        try:
            refused = await self.publisher.send_events(payload)  # type: ignore[attr-defined]
        except PublishRejected as exc:
            refused = {i: exc.reasons.get(i) or str(exc) for i in range(len(ids))}
            self.last_error = str(exc)
        except (PublishError, OSError, TimeoutError) as exc:
            self.stats.event_batches_failed += 1
            self.last_error = str(exc)
            loop = asyncio.get_running_loop()
            self._retry_at = loop.time() + self._retry_backoff.next_delay_s()
            return
        parked = {ids[i]: r for i, r in (refused or {}).items() if 0 <= i < len(ids)}
        for event_id, reason in parked.items():
            await self._store(events.park, event_id, f"server: {reason}")
        self.stats.events_parked += len(parked)
        accepted = [i for i in ids if i not in parked]
        await self._store(events.ack, accepted)
        self.stats.events_acked += len(accepted)

    # --- the event data recorder's windows (storage.edr_upload) ------------------------

    async def _edr_round(self, records_idle: bool) -> bool:
        """Start the recorder's next message when its turn has come; True if one was."""
        if self.edr is None or self._edr_in_flight:
            return False
        loop = asyncio.get_running_loop()
        if self._edr_next is None:
            if loop.time() < self._edr_look_at:
                return False
            try:
                self._edr_next = await self._in_storage(
                    self.edr.next_message, self.expected_vehicle or ""
                )
                self.edr_progress = await self._in_storage(self.edr.progress)
            except (sqlite3.Error, TimeoutError, ValueError) as exc:
                # a failing recorder's file must not hold up the heading records
                if self.last_error != f"edr upload: {exc}":  # once per distinct error
                    log.warning("uplink.edr_upload_failed", error=str(exc))
                self.last_error = f"edr upload: {exc}"
                self._edr_next = None
            if self._edr_next is None:
                self._edr_look_at = loop.time() + self.settings.edr_poll_s
                return False
        edr_id, part, payload = self._edr_next
        if part >= 0 and not records_idle and self._edr_credit < 0:
            return False  # a raw chunk waits for its share; the summary never does
        self._edr_next = None
        self._edr_in_flight = True
        if part >= 0 and not records_idle:
            self._edr_credit -= len(payload)
        self.stats.edr_bytes_sent += len(payload)
        self._spawn(self._deliver_edr(edr_id, part, payload))
        return True

    async def _deliver_edr(self, edr_id: int, part: int, payload: bytes) -> None:
        assert self.edr is not None
        try:
            await self.publisher.send_edr(payload)  # type: ignore[attr-defined]
        except (PublishError, PublishRejected, OSError, TimeoutError) as exc:
            # sent again after the backoff: a part is not accepted until acknowledged (a
            # broker that refuses it, not authorised, is a configuration to fix, counted)
            self.stats.edr_failed += 1
            self.last_error = f"edr {edr_id} part {part}: {exc}"
            loop = asyncio.get_running_loop()
            self._retry_at = loop.time() + self._retry_backoff.next_delay_s()
        else:
            await self._store(self.edr.accepted, edr_id, part)
            if part < 0:
                self.stats.edr_summaries_acked += 1
            else:
                self.stats.edr_chunks_acked += 1
        finally:
            self._edr_in_flight = False
            self._edr_look_at = 0.0  # the next part now
            self._wake.set()

    async def _store(self, fn: Callable[..., int | None], *args: object) -> None:
        try:
            await self._in_storage(fn, *args)
        except Exception as exc:
            # Whatever the store raised (its typed errors, a driver's untyped one), the
            # records stay in the outbox and go again: a duplicate at worst, never a loss.
            self.last_error = f"outbox: {exc}"
            log.warning("uplink.outbox_failed", error=str(exc))
