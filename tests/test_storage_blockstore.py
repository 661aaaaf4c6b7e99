"""BlockStore on real SQLite files: round trip, corruption, seq, outbox, retention, disk full."""

import dataclasses
import itertools
import math
import sqlite3

import numpy as np
import pytest
import structlog

from gyrogate.records import GpsFix, HeadingRecord
from gyrogate.storage import (
    BlockStore,
    CorruptBlockError,
    ImuConfig,
    StorageFullError,
    make_engine,
)

T0 = 1.765e9  # UTC Unix seconds
RATE_HZ = 240.0


def block_for(seq: int, n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A reproducible block: random words, 240 Hz times continuing from block to block."""
    rng = np.random.default_rng(seq)
    words = rng.integers(0, 1 << 16, size=(n, 12), dtype=np.uint16)
    t = T0 + (seq * 40 + np.arange(n)) / RATE_HZ + rng.normal(0, 1e-5, n)
    return words, t


def record(i: int, vehicle: str = "car-001") -> HeadingRecord:
    return HeadingRecord(
        vehicle=vehicle,
        t_unix_s=T0 + i,
        lat_deg=48.1 + i * 1e-5,
        lon_deg=11.5,
        speed_mps=12.5,
        cog_deg=87.0,
        heading_deg=(i * 7.3) % 360,
        heading_sigma_deg=0.8,
        pitch_deg=-1.2,
        roll_deg=0.4,
        gyro_bias_dps=(0.01, -0.02, float("nan")),
        mag_ok=True,
        gps_ok=i % 2 == 0,
        method="fused",
    )


@pytest.fixture
def db(tmp_path):
    return tmp_path / "gyrogate.db"


def test_engine_pragmas(db):
    engine = make_engine(db, busy_timeout_s=2.5)
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 2500
    engine.dispose()
    normal = make_engine(db, synchronous="NORMAL")
    with normal.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 1
    normal.dispose()


def test_blocks_round_trip_bit_exact(db):
    with BlockStore.open(db) as store:
        cfg_id = store.set_config(ImuConfig(240.0, 819.2, 300, 4, ("+x", "+y", "+z")))
        seqs = [store.append_block(*block_for(i)) for i in range(1, 11)]
        short = store.append_block(*block_for(99, n=7))  # a partial block at shutdown
    assert seqs == list(range(1, 11)) and short == 11
    with BlockStore.open(db) as store:
        got = list(store.iter_blocks())
        assert [b.seq for b in got] == [*seqs, short]
        for b in got[:-1]:
            words, t = block_for(b.seq)
            assert b.words.dtype == np.uint16 and np.array_equal(b.words, words)
            assert b.t_s.tobytes() == t.tobytes()
            assert (b.t_first_s, b.t_last_s) == (t[0], t[-1])
            assert b.config_id == cfg_id
        assert len(got[-1]) == 7 and np.array_equal(got[-1].words, block_for(99, n=7)[0])
        assert store.config(cfg_id).mounting == ("+x", "+y", "+z")
        assert [b.seq for b in store.iter_blocks(3, 6)] == [3, 4, 5]
        assert store.verify_blocks() == []
        assert store.integrity_check() == "ok"


def test_time_range_selects_overlapping_blocks(db):
    with BlockStore.open(db) as store:
        for i in range(1, 8):
            store.append_block(*block_for(i))
        t_lo, t_hi = block_for(4)[1][0], block_for(6)[1][0]
        got = [b.seq for b in store.iter_blocks(t_start_s=t_lo, t_stop_s=t_hi, batch=2)]
        assert got == [4, 5]


def test_same_config_is_stored_once(db):
    cfg = ImuConfig(240.0, 819.2, 300, 4, ("-y", "+x", "+z"))
    with BlockStore.open(db) as store:
        a = store.set_config(cfg)
        b = store.set_config(dataclasses.replace(cfg))
        c = store.set_config(dataclasses.replace(cfg, rate_hz=819.2))
    assert a == b != c


def _corrupt_row(db, seq: int, column: str) -> None:
    con = sqlite3.connect(db)
    blob = bytearray(con.execute(f"SELECT {column} FROM blocks WHERE seq=?", (seq,)).fetchone()[0])
    blob[len(blob) // 2] ^= 0x10
    con.execute(f"UPDATE blocks SET {column}=? WHERE seq=?", (bytes(blob), seq))
    con.commit()
    con.close()


@pytest.mark.parametrize("column", ["words", "t_s"])
def test_corrupt_row_is_reported_not_used(db, column):
    with BlockStore.open(db) as store:
        for i in range(1, 6):
            store.append_block(*block_for(i))
    _corrupt_row(db, 3, column)
    with BlockStore.open(db) as store, structlog.testing.capture_logs() as logs:
        assert [b.seq for b in store.iter_blocks()] == [1, 2, 4, 5]
        assert store.stats.corrupt_blocks == 1 and store.stats.corrupt_seqs == [3]
        assert [e["seq"] for e in logs if e["event"] == "storage.corrupt_block"] == [3]
        with pytest.raises(CorruptBlockError) as err:
            list(store.iter_blocks(on_corrupt="raise"))
        assert err.value.seq == 3
        assert store.verify_blocks() == [3]


def test_header_that_disagrees_with_the_blob_is_corrupt(db):
    with BlockStore.open(db) as store:
        store.append_block(*block_for(1))
    con = sqlite3.connect(db)
    con.execute("UPDATE blocks SET t_first_s = t_first_s + 1 WHERE seq = 1")
    con.commit()
    con.close()
    with BlockStore.open(db) as store:
        assert store.verify_blocks() == [1]


def test_flipped_byte_in_the_file_is_detected(db):
    with BlockStore.open(db) as store:
        for i in range(1, 21):
            store.append_block(*block_for(i))
    # close() checkpointed: every block is in the main file now.
    assert not db.with_name(db.name + "-wal").exists() or (
        db.with_name(db.name + "-wal").stat().st_size == 0
    )
    raw = bytearray(db.read_bytes())
    needle = block_for(13)[0].astype("<u2").tobytes()
    at = raw.find(needle)
    assert at > 0 and raw.find(needle, at + 1) < 0
    raw[at + 100] ^= 0xFF
    db.write_bytes(bytes(raw))
    with BlockStore.open(db) as store:
        assert store.integrity_check() == "ok"  # the b-tree is fine; only the payload is not
        assert store.verify_blocks() == [13]
        assert len(list(store.iter_blocks())) == 19


def test_seq_continues_after_reopen(db):
    with BlockStore.open(db) as store:
        for i in range(1, 4):
            store.append_block(*block_for(i))
        first = store.add_heading_record(record(0))
    with BlockStore.open(db) as store:
        assert store.next_block_seq == 4
        assert store.append_block(*block_for(4)) == 4
        assert first.seq == 1
        assert store.add_heading_record(record(1)).seq == 2
        assert store.add_heading_record(record(0, vehicle="car-002")).seq == 1


def test_fixes_round_trip_with_missing_values(db):
    fixes = [
        GpsFix(T0, 48.1, 11.5, 520.0, 13.2, 271.5, True, 0.9, 8),
        GpsFix(T0 + 1, math.nan, math.nan, math.nan, math.nan, math.nan, False),
    ]
    with BlockStore.open(db) as store:
        assert store.add_fixes(fixes) == 2
        assert store.add_fixes([]) == 0
        got = store.fixes()
        assert [f.t_unix_s for f in store.fixes(T0 + 0.5)] == [T0 + 1]
        assert [f.t_unix_s for f in store.fixes(t_stop_s=T0 + 0.5)] == [T0]
    assert got[0] == fixes[0]
    assert not got[1].valid and all(
        math.isnan(x) for x in (got[1].lat_deg, got[1].alt_m, got[1].hdop)
    )


def test_heading_records_and_outbox(db):
    with BlockStore.open(db) as store:
        saved = [store.add_heading_record(record(i)) for i in range(5)]
        assert [r.seq for r in saved] == [1, 2, 3, 4, 5]
        peek = store.outbox_peek(3)
        assert [e.key for e in peek] == [("car-001", 1), ("car-001", 2), ("car-001", 3)]
        r = peek[0].record
        assert r == dataclasses.replace(saved[0], gyro_bias_dps=r.gyro_bias_dps)
        assert r.gyro_bias_dps[:2] == (0.01, -0.02) and math.isnan(r.gyro_bias_dps[2])
        # Peeking removes nothing; a failed attempt is counted; only an ack deletes.
        assert store.outbox_count() == 5
        assert store.outbox_attempted(peek, error="PUBACK timeout") == 3
        assert store.outbox_peek(1)[0].attempts == 1
        assert store.outbox_peek(1)[0].last_error == "PUBACK timeout"
        assert store.outbox_ack([("car-001", 1), saved[1]]) == 2
        assert store.outbox_ack([("car-001", 1)]) == 0
        assert store.outbox_park([saved[2]], reason="HTTP 422") == 1
        assert [e.record.seq for e in store.outbox_peek()] == [4, 5]
        assert [e.record.seq for e in store.outbox_peek(include_parked=True)] == [3, 4, 5]
        assert store.outbox_count(include_parked=False) == 2
    with BlockStore.open(db) as store:  # the outbox survives a restart
        assert store.outbox_count() == 3
        assert [r.seq for r in store.heading_records()] == [1, 2, 3, 4, 5]
        assert store.outbox_unpark() == 1
        assert [e.record.seq for e in store.outbox_peek()] == [3, 4, 5]


def test_retention_evicts_oldest_blocks_first_and_keeps_unsent_records(db):
    max_bytes = 200_000
    # NORMAL: durability is not the subject here, and FULL costs an fsync per block.
    with BlockStore.open(
        db, max_bytes=max_bytes, retention_check_every=1, synchronous="NORMAL"
    ) as store:
        unsent = [store.add_heading_record(record(i)) for i in range(50)]
        store.checkpoint("TRUNCATE")
        base_bytes = store.size().used_bytes  # schema and records: what blocks cannot use
        with structlog.testing.capture_logs() as logs:
            for i in range(1, 351):
                assert store.append_block(*block_for(i)) == i
                assert store.size().used_bytes <= max_bytes + 8192
        evictions = [e for e in logs if e["event"] == "storage.evicted"]
        assert evictions and all(e["kind"] == "blocks" for e in evictions)
        # Each eviction takes the oldest blocks left: consecutive, increasing seq ranges.
        assert evictions[0]["seq_first"] == 1
        for a, b in itertools.pairwise(evictions):
            assert b["seq_first"] == a["seq_last"] + 1
        lo, hi = store.block_seq_range()
        assert hi == 350 and lo == evictions[-1]["seq_last"] + 1
        assert [b.seq for b in store.iter_blocks()] == list(range(lo, 351))
        # Three 1.3 kB blocks fill a 4 KiB page; eviction goes down to 90 % of the bound and
        # the WAL takes its share between checkpoints, so blocks use most of what is left.
        block_bytes = (hi - lo + 1) * 4096 / 3
        assert 0.5 * (max_bytes - base_bytes) < block_bytes < max_bytes - base_bytes
        assert store.stats.blocks_evicted == lo - 1
        assert store.outbox_count() == 50
        kept = store.outbox_peek(100)
        assert [e.key for e in kept] == [u.key for u in unsent]
        assert [e.record.heading_deg for e in kept] == [u.heading_deg for u in unsent]
        assert store.integrity_check() == "ok"
    with BlockStore.open(db) as store:  # seq continues past the evicted ones
        assert store.next_block_seq == 351


def test_seq_survives_evicting_every_block(db):
    with BlockStore.open(db, max_bytes=10_000_000) as store:
        for i in range(1, 6):
            store.append_block(*block_for(i))
        store._evict_oldest_blocks(10, "test", store.size())
        assert store.block_seq_range() is None
    with BlockStore.open(db) as store:
        assert store.append_block(*block_for(6)) == 6


def test_sent_records_go_only_after_every_block(db):
    with BlockStore.open(db, max_bytes=10_000_000) as store:
        recs = [store.add_heading_record(record(i)) for i in range(10)]
        store.add_fixes([GpsFix(T0 + i, 48.0, 11.0, 500.0, 1.0, 2.0, True) for i in range(10)])
        store.append_block(*block_for(1))
        store.outbox_ack(recs[:6])
        store.max_bytes = 1  # everything is over budget now
        store.enforce_retention()
        assert store.block_seq_range() is None
        assert [r.seq for r in store.heading_records()] == [7, 8, 9, 10]  # the unsent
        assert store.fixes() == []
        assert store.outbox_count() == 4
        assert store.stats.records_evicted == 6
    with BlockStore.open(db) as store:
        assert store.add_heading_record(record(11)).seq == 11


def test_disk_full_evicts_and_retries_without_corruption(db):
    # 50 pages of 4 KiB: the database cannot grow past 200 KiB, as on a full card.
    with (
        BlockStore.open(db, max_page_count=50) as store,
        structlog.testing.capture_logs() as logs,
    ):
        for i in range(1, 301):
            assert store.append_block(*block_for(i)) == i
        assert store.stats.full_events > 0
        assert store.stats.last_error.startswith("storage full")
        full = [e for e in logs if e["event"] == "storage.full"]
        evicted = [e for e in logs if e["event"] == "storage.evicted"]
        assert full and evicted and all(e["reason"] == "disk full" for e in evicted)
        lo, hi = store.block_seq_range()
        assert hi == 300 and [b.seq for b in store.iter_blocks()] == list(range(lo, 301))
        assert store.verify_blocks() == []
        assert store.integrity_check() == "ok"
        for b in store.iter_blocks(295):
            assert np.array_equal(b.words, block_for(b.seq)[0])


def test_disk_full_of_unsent_records_raises_and_stays_sound(db):
    with BlockStore.open(db, max_page_count=30) as store:
        saved = []
        with pytest.raises(StorageFullError):
            for i in range(100_000):
                saved.append(store.add_heading_record(record(i)))
        n = len(saved)
        assert n > 100
        assert store.outbox_count() == n  # nothing unsent was evicted to make room
        assert store.integrity_check() == "ok"
        # Once the server acknowledged some, their room is reused.
        store.outbox_ack(saved[:50])
        assert store.add_heading_record(record(n)).seq == n + 1
        assert store.outbox_count() == n - 50 + 1
        assert store.integrity_check() == "ok"


def test_storage_thread_and_uplink_thread_share_the_store(db):
    import threading

    errors: list[BaseException] = []
    delivered: list[tuple[str, int]] = []
    done = threading.Event()

    with BlockStore.open(db, synchronous="NORMAL") as store:

        def acquisition():
            try:
                for i in range(1, 201):
                    store.append_block(*block_for(i))
                    if i % 4 == 0:
                        store.add_heading_record(record(i))
            except BaseException as e:
                errors.append(e)
            finally:
                done.set()

        def uplink():
            try:
                while not done.is_set() or store.outbox_count():
                    batch = store.outbox_peek(5)
                    store.outbox_ack(batch)
                    delivered.extend(e.key for e in batch)
                    sum(1 for _ in store.iter_blocks(batch=16))
            except BaseException as e:
                errors.append(e)

        threads = [threading.Thread(target=acquisition), threading.Thread(target=uplink)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert errors == []
        assert delivered == [("car-001", s) for s in range(1, 51)]  # each once, in order
        assert store.block_count() == 200 and store.outbox_count() == 0
        assert store.integrity_check() == "ok"


def test_read_only_store_reads_beside_the_writer_and_never_writes(db, tmp_path):
    from gyrogate.storage import StorageError, migrate

    with BlockStore.open(db) as writer:
        writer.append_block(*block_for(1))
        writer.add_heading_record(record(1))
        with BlockStore.open(db, read_only=True) as reader:
            writer.append_block(*block_for(2))  # the reader sees commits made after it opened
            assert [b.seq for b in reader.iter_blocks()] == [1, 2]
            assert reader.outbox_count() == 1
            with pytest.raises(StorageError, match="read-only"):
                reader.append_block(*block_for(3))
            with pytest.raises(StorageError, match="read-only"):
                reader.outbox_ack([("car-001", 1)])
            assert reader.enforce_retention() == 0
        assert writer.append_block(*block_for(3)) == 3
    old = tmp_path / "old.db"
    engine = make_engine(old)
    migrate(engine, target=1)
    engine.dispose()
    with pytest.raises(StorageError, match="read-write to upgrade"):
        BlockStore.open(old, read_only=True)


def test_one_writer_at_a_time(db):
    from gyrogate.storage import StorageError

    with BlockStore.open(db) as store:
        store.append_block(*block_for(1))
        with pytest.raises(StorageError, match="already open for writing"):
            BlockStore.open(db)
        with BlockStore.open(db, read_only=True) as reader:
            assert reader.next_block_seq == 2
    with BlockStore.open(db) as store:  # released on close
        assert store.append_block(*block_for(2)) == 2
