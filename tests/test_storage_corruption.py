"""A corrupt recording database (a real file damaged on disk): 8 KiB of garbage in the
middle, a truncated file, a bad header; found at open, or while writing.

Export salvages every readable block and says what it skipped; a store opened to record
(on_corrupt="recover", the daemon's) sets the file aside, starts a new database and carries
the sequence numbers and the unsent records over; the daemon as a real process goes on.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _daemon_proc import log_text, start_daemon, stop, wait_status

from gyrogate.records import GpsFix, HeadingRecord
from gyrogate.storage import BlockStore, DatabaseCorruptError
from gyrogate.storage.recording import database_path

N_BLOCKS = 600
N_RECORDS = 30


def block_for(seq: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seq)
    words = rng.integers(0, 1 << 16, size=(40, 12), dtype=np.uint16)
    # Readable frames (neither all-ones nor all-zeros), so export keeps every one.
    words[:, 0] = 0x1234
    return words, 1.765e9 + (seq * 40 + np.arange(40)) / 240.0


def record(i: int) -> HeadingRecord:
    return HeadingRecord(
        vehicle="car-001",
        seq=0,
        v=1,
        t_unix_s=1.765e9 + i,
        lat_deg=42.0,
        lon_deg=23.0,
        speed_mps=10.0,
        cog_deg=90.0,
        heading_deg=91.0,
        heading_sigma_deg=1.0,
        pitch_deg=0.0,
        roll_deg=0.0,
        gyro_bias_dps=(0.0, 0.0, 0.0),
        mag_ok=True,
        gps_ok=True,
        method="fused",
    )


def make_db(path: Path) -> None:
    """Records first (low pages, the outbox), then the blocks and fixes."""
    with BlockStore.open(path) as store:
        for i in range(N_RECORDS):
            store.add_heading_record(record(i))
        store.outbox_ack([("car-001", 1), ("car-001", 2)])
        for seq in range(1, N_BLOCKS + 1):
            store.append_block(*block_for(seq))
            if seq % 5 == 0:
                t = 1.765e9 + seq / 6
                store.add_fixes([GpsFix(t, 42.0, 23.0, 500.0, 10.0, 90.0, True, 1.0, 8)])


def garbage_in_the_middle(path: Path, nbytes: int = 8192) -> None:
    size = path.stat().st_size
    with open(path, "r+b") as fh:
        fh.seek((size // 2) & ~4095)
        fh.write(np.random.default_rng(1).bytes(nbytes))


def truncate_to_half(path: Path) -> None:
    os.truncate(path, (path.stat().st_size // 2) & ~4095)


def bad_header(path: Path) -> None:
    with open(path, "r+b") as fh:
        fh.write(b"this is no database file")


def _export(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "gyrogate", "export", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


@pytest.fixture
def db(tmp_path: Path) -> Path:
    path = database_path(tmp_path / "data")
    path.parent.mkdir()
    make_db(path)
    return path


def test_garbage_in_the_middle_is_found_and_every_readable_block_exported(
    db: Path, tmp_path: Path
) -> None:
    garbage_in_the_middle(db)
    with BlockStore.open(db, read_only=True) as store:
        assert store.quick_check() != "ok"
        seqs = [b.seq for b in store.iter_blocks()]
        lost = sorted(set(range(1, N_BLOCKS + 1)) - set(seqs))
        assert 0 < len(lost) < 20, lost  # two pages' worth, no more
        assert seqs == sorted(seqs) and seqs[-1] == N_BLOCKS
        assert store.stats.unreadable, "the skipped rows are reported"
        for b in store.iter_blocks(seqs[-1]):
            assert np.array_equal(b.words, block_for(b.seq)[0])
    out = tmp_path / "out"
    done = _export("--data-dir", str(db.parent), "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    assert "skipped (unreadable): blocks seq" in done.stderr
    with open(out / "imu.csv", newline="") as fh:
        rows = sum(1 for _ in csv.reader(fh)) - 1
    assert rows == 40 * len(seqs)


@pytest.mark.parametrize("damage", [truncate_to_half, bad_header])
def test_export_of_an_unreadable_file_is_one_line_and_exit_1(db: Path, tmp_path: Path, damage):
    damage(db)
    done = _export("--db", str(db), "--out", str(tmp_path / "o"))
    if done.returncode == 0:  # a truncated file may still give up its first half
        assert "skipped (unreadable)" in done.stderr
    else:
        assert done.returncode == 1
        assert done.stderr.count("\n") == 1 and "cannot read" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("damage", [garbage_in_the_middle, truncate_to_half, bad_header])
def test_recording_store_sets_a_corrupt_file_aside_and_goes_on(db: Path, damage) -> None:
    damage(db)
    # Not asked to recover: the damage is reported (typed, or by the check) and the file
    # left as it is.
    try:
        with BlockStore.open(db) as store:
            assert store.quick_check() != "ok"
    except DatabaseCorruptError:
        pass
    assert sorted(p.name for p in db.parent.iterdir() if ".corrupt-" in p.name) == []
    with BlockStore.open(db, on_corrupt="recover") as store:
        (rec,) = store.stats.recoveries
        aside = Path(rec["set_aside"])
        assert aside.exists() and aside.name.startswith("gyrogate.db.corrupt-")
        assert store.quick_check() == "ok" and store.block_count() == 0
        # Sequence numbers go on (the server would take a reused seq for a duplicate) ...
        assert store.next_block_seq > N_BLOCKS
        assert store.append_block(*block_for(9999)) == store.next_block_seq - 1
        assert store.add_heading_record(record(98)).seq > N_RECORDS
        # ... and every unsent record that could be read is still to be sent.
        unsent = [e.record.seq for e in store.outbox_peek(1000)][:-1]
        assert rec["records_carried"] == len(unsent)
        if damage is garbage_in_the_middle:
            assert unsent == list(range(3, N_RECORDS + 1))
        if unsent:
            new = store.add_heading_record(record(99))
            assert new.seq > max(unsent)
    # A second open finds a sound file: no new recovery.
    with BlockStore.open(db, on_corrupt="recover") as store:
        assert store.stats.recoveries == []


def test_corruption_found_while_writing_sets_the_file_aside_once(db: Path) -> None:
    with BlockStore.open(db, on_corrupt="recover") as store:
        assert store.stats.recoveries == []
        _ruin_all_but_the_header(store, db)
        seq = store.append_block(*block_for(1))  # no exception: a new database
        assert seq == N_BLOCKS + 1
        assert len(store.stats.recoveries) == 1
        for i in range(5):
            assert store.append_block(*block_for(2 + i)) == seq + 1 + i
        # Not known to this writer yet, and unreadable: past anything the file could hold.
        assert store.add_heading_record(record(100)).seq > N_RECORDS
        assert len(store.stats.recoveries) == 1
        assert store.quick_check() == "ok"
        # A card that corrupts the new file at once: not a file set aside per write, the
        # error reaches the caller (the daemon counts it and logs it once).
        _ruin_all_but_the_header(store, db)
        with pytest.raises(DatabaseCorruptError):
            store.append_block(*block_for(50))
        assert len(store.stats.recoveries) == 1
        aside = [p for p in db.parent.iterdir() if ".corrupt-" in p.name]
        assert len([p for p in aside if not p.name.endswith(("-wal", "-shm"))]) == 1


def _ruin_all_but_the_header(store: BlockStore, db: Path) -> None:
    store.checkpoint("TRUNCATE")
    store.engine.dispose()  # the next write reads the pages from the card again
    with open(db, "r+b") as fh:
        fh.seek(4096)
        fh.write(np.random.default_rng(2).bytes(max(4096, db.stat().st_size - 4096)))


@pytest.mark.parametrize("damage", [garbage_in_the_middle, truncate_to_half, bad_header])
def test_daemon_starts_on_a_corrupt_database(tmp_path: Path, damage) -> None:
    data = tmp_path / "data"
    data.mkdir()
    make_db(database_path(data))
    damage(database_path(data))
    proc = start_daemon(data)
    try:
        s = wait_status(
            proc, data, lambda s: s["ready"] and s["storage"]["last_seq"] > N_BLOCKS, timeout_s=60
        )
        (rec,) = s["storage"]["recoveries"]
        assert Path(rec["set_aside"]).exists()
        assert any("database corrupt" in e["error"] for e in s["errors"])
    finally:
        assert stop(proc) == 0, log_text(data)
    log = log_text(data)
    assert log.count('"storage.corrupt_recovered"') == 1
    assert "Traceback" not in log
    with BlockStore.open(database_path(data), read_only=True) as store:
        assert store.integrity_check() == "ok"
