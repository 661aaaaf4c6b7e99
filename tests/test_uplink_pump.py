"""The store-and-forward pump over a real BlockStore, with a scripted publisher."""

from __future__ import annotations

import asyncio
import json

from gyrogate.bench.uplink_rig import make_record
from gyrogate.storage import BlockStore
from gyrogate.uplink.pump import Pump
from gyrogate.uplink.settings import PumpSettings
from gyrogate.uplink.wire import PublishError, PublishRejected, encode_record

# each live record at once (the default holds 3 s: tests/test_uplink_commands.py has a hold)
SETTINGS = PumpSettings(
    batch_max_bytes=1024,
    window_bytes=2048,
    idle_s=0.02,
    retry_initial_s=0.01,
    retry_max_s=0.05,
    max_batch_age_s=0.0,
)


class FakePublisher:
    """Acks after `delay_s`; `fail` / `reject` decide per batch (by its first seq)."""

    max_records = 1000

    def __init__(self, delay_s: float = 0.01) -> None:
        self.delay_s = delay_s
        self.connected = True
        self.batches: list[list[int]] = []
        self.payloads: list[bytes] = []
        self.fail: set[int] = set()
        self.reject: set[int] = set()
        self.in_flight = 0
        self.max_in_flight_bytes = 0
        self._bytes = 0

    def ready(self) -> bool:
        return self.connected

    def status(self) -> dict:
        return {}

    async def send(self, records, payload: bytes) -> None:
        seqs = [r.seq for r in records]
        self.batches.append(seqs)
        self.payloads.append(payload)
        self._bytes += len(payload)
        self.max_in_flight_bytes = max(self.max_in_flight_bytes, self._bytes)
        try:
            await asyncio.sleep(self.delay_s)
            if seqs[0] in self.fail:
                self.fail.discard(seqs[0])
                raise PublishError("ack lost")
            if seqs[0] in self.reject:
                raise PublishRejected("HTTP 400 unknown device")
        finally:
            self._bytes -= len(payload)

    def sent(self) -> list[int]:
        return [s for b in self.batches for s in b]


async def run_until(pump: Pump, pred, timeout_s: float = 10.0) -> None:
    task = asyncio.create_task(pump.run())
    try:
        deadline = asyncio.get_running_loop().time() + timeout_s
        while not pred():
            assert asyncio.get_running_loop().time() < deadline, pump.status()
            await asyncio.sleep(0.01)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def test_backlog_batches_stay_within_the_byte_budget_and_window(tmp_path):
    with BlockStore.open(tmp_path / "gw.db") as store:
        seqs = [store.add_heading_record(make_record(i)).seq for i in range(60)]
        pub = FakePublisher(delay_s=0.03)
        pump = Pump(store, pub, SETTINGS)
        asyncio.run(run_until(pump, lambda: store.outbox_count() == 0))
        assert sorted(pub.sent()) == seqs  # each exactly once
        assert all(len(p) <= SETTINGS.batch_max_bytes for p in pub.payloads)
        assert max(len(b) for b in pub.batches) >= 2  # batched
        assert pub.max_in_flight_bytes <= SETTINGS.window_bytes
        # Each payload is a JSON array of the stored records' wire form.
        first = json.loads(pub.payloads[0])
        assert first[0] == store.heading_records(start_seq=seqs[0], limit=1)[0].to_wire()


def test_live_records_go_before_the_backlog(tmp_path):
    with BlockStore.open(tmp_path / "gw.db") as store:
        seqs = [store.add_heading_record(make_record(i)).seq for i in range(200)]
        pub = FakePublisher(delay_s=0.05)
        pump = Pump(store, pub, SETTINGS)

        async def main() -> None:
            task = asyncio.create_task(pump.run())
            await asyncio.sleep(0.15)  # the backlog is flowing
            live = store.add_heading_record(make_record(999))
            pump.offer(live)
            while live.seq not in pub.sent():
                await asyncio.sleep(0.005)
            position = pub.sent().index(live.seq)
            backlog_before = len([s for s in pub.sent()[:position] if s != live.seq])
            assert backlog_before < 200 / 2, backlog_before  # did not wait for the backlog
            while store.outbox_count():
                await asyncio.sleep(0.01)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

        asyncio.run(main())
        assert sorted(pub.sent()) == [*seqs, seqs[-1] + 1]  # the live one not sent again


def test_failed_batch_is_resent_and_a_rejected_one_parked(tmp_path):
    with BlockStore.open(tmp_path / "gw.db") as store:
        seqs = [store.add_heading_record(make_record(i)).seq for i in range(20)]
        pub = FakePublisher()
        pub.fail = {seqs[0]}
        pub.reject = set()
        pump = Pump(store, pub, PumpSettings(batch_max_bytes=400, window_bytes=400, idle_s=0.02))
        # seq 5 alone per batch (batch of one record under 400 bytes): reject it
        pub.reject = {seqs[5]}
        asyncio.run(run_until(pump, lambda: store.outbox_count(include_parked=False) == 0))
        sent = pub.sent()
        assert sent.count(seqs[0]) == 2  # the lost ack: sent again, the only duplicate
        assert all(sent.count(s) == 1 for s in seqs[1:])
        assert store.outbox_count(include_parked=True) == 1
        parked = store.outbox_peek(include_parked=True)[0]
        assert parked.record.seq == seqs[5] and parked.parked
        assert "400" in parked.last_error
        attempted = pump.stats.batches_failed
        assert attempted == 1


def test_restart_resumes_exactly_where_the_acknowledgements_stopped(tmp_path):
    path = tmp_path / "gw.db"
    with BlockStore.open(path) as store:
        seqs = [store.add_heading_record(make_record(i)).seq for i in range(30)]
        pub = FakePublisher()
        pump = Pump(store, pub, SETTINGS)
        asyncio.run(run_until(pump, lambda: store.outbox_count() <= 18))
        first_run = set(pub.sent())
        left = {e.record.seq for e in store.outbox_peek(100)}
    # Everything acked is gone, everything else is still there (in flight at the stop too).
    assert left == set(seqs) - (first_run - left)
    assert 0 < len(left) < 30
    with BlockStore.open(path) as store:
        pub2 = FakePublisher()
        pump2 = Pump(store, pub2, SETTINGS)
        asyncio.run(run_until(pump2, lambda: store.outbox_count() == 0))
        assert set(pub2.sent()) == left
        assert len(pub2.sent()) == len(left)


def test_nothing_is_sent_while_the_publisher_is_down(tmp_path):
    with BlockStore.open(tmp_path / "gw.db") as store:
        seqs = [store.add_heading_record(make_record(i)).seq for i in range(5)]
        pub = FakePublisher()
        pub.connected = False
        pump = Pump(store, pub, SETTINGS)

        async def main() -> None:
            task = asyncio.create_task(pump.run())
            await asyncio.sleep(0.2)
            assert pub.batches == []
            pub.connected = True
            while store.outbox_count():
                await asyncio.sleep(0.01)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

        asyncio.run(main())
        assert sorted(pub.sent()) == seqs


def test_record_encoding_is_the_design_record():
    rec = make_record(3)
    obj = json.loads(encode_record(rec))
    assert set(obj) == {
        "v", "vehicle", "seq", "t", "lat", "lon", "speed_mps", "cog_deg", "heading_deg",
        "heading_sigma_deg", "pitch_deg", "roll_deg", "gyro_bias_dps", "mag_ok", "gps_ok",
        "method",
    }  # fmt: skip
