"""A real full filesystem: a 1 MiB tmpfs as the card (needs root to mount; skipped otherwise).

Two ways a card fills: the recording itself grows into the last free byte, or another
process takes it. Either way writes go on (old blocks evicted), and the file stays sound.
"""

import contextlib
import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import structlog

sys.path.insert(0, str(Path(__file__).parent))
from _daemon_proc import log_text, read_status, start_daemon, stop, wait_status, write_config

from gyrogate.storage import BlockStore


def block_for(seq: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seq)
    words = rng.integers(0, 1 << 16, size=(40, 12), dtype=np.uint16)
    return words, 1.765e9 + (seq * 40 + np.arange(40)) / 240.0


@pytest.fixture
def card(tmp_path):
    mnt = tmp_path / "card"
    mnt.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a 1 MiB tmpfs here: {done.stderr.strip() or done.returncode}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _free_bytes(path) -> int:
    fs = os.statvfs(path)
    return fs.f_bavail * fs.f_frsize


def _check(store: BlockStore, last: int) -> None:
    assert store.integrity_check() == "ok"
    assert store.verify_blocks() == []
    lo, hi = store.block_seq_range()
    assert hi == last
    assert [b.seq for b in store.iter_blocks()] == list(range(lo, last + 1))
    b = next(store.iter_blocks(last))
    assert np.array_equal(b.words, block_for(last)[0])


def test_recording_fills_the_card(card):
    db = card / "gyrogate.db"
    with BlockStore.open(db) as store, structlog.testing.capture_logs() as logs:
        for seq in range(1, 1201):  # 1.6 MB of blocks onto a 1 MiB card
            assert store.append_block(*block_for(seq)) == seq
            assert _free_bytes(card) > 0
        assert store.stats.blocks_evicted > 0
        assert {e["reason"] for e in logs if e["event"] == "storage.evicted"} == {"disk space"}
        assert store.stats.full_events == 0  # evicted in time, never hit the wall
        _check(store, 1200)
        assert store.block_count() > 300  # and the card is put to use, not emptied


def test_another_process_takes_the_last_byte(card):
    db = card / "gyrogate.db"
    with BlockStore.open(db) as store:
        for seq in range(1, 301):
            store.append_block(*block_for(seq))
        fd = os.open(card / "ballast", os.O_WRONLY | os.O_CREAT)
        try:
            while True:
                os.write(fd, b"\0" * 4096)
        except OSError:
            pass
        finally:
            os.close(fd)
        assert _free_bytes(card) == 0
        with structlog.testing.capture_logs() as logs:
            for seq in range(301, 701):
                assert store.append_block(*block_for(seq)) == seq
        events = {e["event"] for e in logs}
        assert {"storage.full", "storage.reserve_released", "storage.evicted"} <= events
        _check(store, 700)
    with BlockStore.open(db) as store:  # and it opens again, full card and all
        _check(store, 700)
        assert store.next_block_seq == 701


def _events(log: str) -> list[dict]:
    out = []
    for line in log.splitlines():
        with contextlib.suppress(ValueError):
            out.append(json.loads(line))
    return out


def test_daemon_on_a_full_card_keeps_every_record_and_stops_in_time(card, tmp_path) -> None:
    # The card is the data directory: the database, the estimator state and status.json
    # share its 1 MiB, as on a car whose card is its only disk. Records every 0.2 s and no
    # uplink: the outbox grows while the blocks fill the rest.
    config = write_config(tmp_path, daemon_extra="heading_interval_s = 0.2\n")
    proc = start_daemon(card, "--rate-hz", "819.2", config=config)
    t_start = time.monotonic()
    try:
        wait_status(proc, card, lambda s: s["ready"], timeout_s=60.0)
        s = wait_status(proc, card, lambda s: s["storage"]["blocks_evicted"] > 0, timeout_s=300.0)
        evicted, written = s["storage"]["blocks_evicted"], s["outbox"]["records_written"]
        # Well into the full card: blocks evicted again and again, records still coming, and
        # status.json still replaced with fresh figures.
        s = wait_status(
            proc,
            card,
            lambda s: (
                s["storage"]["blocks_evicted"] > evicted + 200
                and s["outbox"]["records_written"] > written + 50
            ),
            timeout_s=300.0,
        )
    finally:
        t_term = time.monotonic()
        code = stop(proc, timeout_s=60.0)
        stop_s = time.monotonic() - t_term
    log = log_text(card)
    assert code == 0, log[-3000:]
    assert stop_s < 10.0, f"SIGTERM took {stop_s:.1f} s (TimeoutStopSec=10s)"
    final = read_status(card)
    assert final is not None and final["pid"] == proc.pid
    assert final["outbox"]["records_failed"] == 0, final["errors"]
    events = _events(log)
    assert not [e for e in events if e["event"] == "storage.record_failed"]
    # Every record is still in the outbox (no uplink): records outrank raw blocks.
    with BlockStore.open(card / "gyrogate.db", read_only=True) as store:
        assert store.integrity_check() == "ok"
        assert store.outbox_count() == final["outbox"]["records_written"]
        assert store.block_count() > 0
    assert not [p.name for p in card.iterdir() if p.name.endswith(".tmp")]
    # Repeated warnings are rate-limited: a line, then a summary a minute.
    minutes = (time.monotonic() - t_start) / 60.0
    counts = Counter(e["event"] for e in events if e.get("level") in ("warning", "error"))
    assert all(n <= 3 + 2 * minutes for n in counts.values()), counts
    assert "Traceback" not in log
