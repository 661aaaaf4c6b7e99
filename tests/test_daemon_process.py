"""The daemon as a real process on the emulators: systemd notify, SIGTERM, replay from raw,
sensor unplug/replug, GPS silence, a full card."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _daemon_proc import (
    log_text,
    read_status,
    start_daemon,
    stop,
    wait_status,
    write_config,
)

from gyrogate.storage import BlockStore
from gyrogate.storage.recording import database_path


def _frames(db: Path) -> tuple[list[int], int]:
    with BlockStore.open(db, read_only=True) as store:
        blocks = list(store.iter_blocks())
        assert store.integrity_check() == "ok"
        assert store.verify_blocks() == []
    return [b.seq for b in blocks], sum(len(b) for b in blocks)


def test_notify_ready_watchdog_status_and_sigterm(tmp_path: Path) -> None:
    sock_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(0.5)
    data = tmp_path / "data"
    env = {"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "300000"}
    proc = start_daemon(data, env=env)
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not (
            any("READY=1" in m for m in seen)
            and any("WATCHDOG=1" in m for m in seen)
            and any("STATUS=" in m and " Hz" in m and "backlog" in m for m in seen)
        ):
            try:
                seen.append(sock.recv(4096).decode())
            except TimeoutError:
                assert proc.poll() is None, log_text(data)
        assert any("READY=1" in m for m in seen), seen
        assert any("WATCHDOG=1" in m for m in seen), seen
        assert any("STATUS=" in m and "missed" in m and "backlog" in m for m in seen), seen
        # READY comes before any watchdog ping: pings only once samples flow.
        first_ready = next(i for i, m in enumerate(seen) if "READY=1" in m)
        first_ping = next(i for i, m in enumerate(seen) if "WATCHDOG=1" in m)
        assert first_ready < first_ping
        wait_status(proc, data, lambda s: s["storage"]["last_seq"] >= 3)
        time.sleep(0.37)  # somewhere inside a block
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(10)
        took_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    assert rc == 0, log_text(data)
    assert took_s < 5.0
    final = read_status(data)
    seqs, frames = _frames(database_path(data))
    # Every poll made it to the database, the partial last block included.
    assert frames == final["acquisition"]["polls"] - final["sensor"]["unreadable_frames"]
    assert seqs == list(range(1, len(seqs) + 1))
    assert (data / "estimator-state.json").exists()


def test_replay_from_raw_gives_the_live_headings(tmp_path: Path) -> None:
    from gyrogate.daemon.pipeline import replay_recording
    from gyrogate.estimator.api import EstimatorContext, make_estimator
    from gyrogate.sim.world import World

    data = tmp_path / "data"
    # The longest hold: however loaded the machine, no fix misses its block.
    config = write_config(tmp_path, daemon_extra="gps_hold_s = 10.0\n")
    proc = start_daemon(data, "--speed", "4", "--duration", "24", config=config)
    assert proc.wait(30) == 0, log_text(data)
    world = World.from_scenario("paper10")
    ctx = EstimatorContext(world.declination_deg, world.field_norm_gauss, world.dip_deg)
    with BlockStore.open(database_path(data), read_only=True) as store:
        live = store.heading_records()
        replay = replay_recording(store, make_estimator("fused", ctx))
    assert len(live) >= 5  # how many depends on the machine's speed: only that records flowed
    t = np.array([r.t_unix_s for r in live])
    idx = np.searchsorted(replay.t_s, t)
    assert np.array_equal(replay.t_s[idx], t)  # records carry the samples' own times
    live_heading = np.array([r.heading_deg for r in live])
    assert np.allclose(replay.heading_deg[idx], live_heading, atol=1e-9, rtol=0)
    live_bias = np.array([r.gyro_bias_dps for r in live])
    assert np.allclose(replay.bias_dps[idx], live_bias, atol=1e-12, rtol=0)
    # The drive heads north-ish at 30-54 s of paper10 and the GPS was heard.
    assert sum(r.gps_ok for r in live) >= len(live) - 3
    assert read_status(data)["gps"]["late_fixes"] == 0
    # export and replay --data-dir read the same recording from raw.
    from gyrogate.cli import main
    from gyrogate.csvio import read_gps_csv, read_heading_csv, read_imu_csv

    out = tmp_path / "csv"
    assert main(["export", "--data-dir", str(data), "--out", str(out)]) == 0
    imu, gps = read_imu_csv(out / "imu.csv"), read_gps_csv(out / "gps.csv")
    assert len(imu) == len(replay) and len(gps) >= 5
    assert np.allclose(imu.t_s, replay.t_s, atol=1e-6, rtol=0)  # 1 us: the CSV's precision
    assert main(["status", "--data-dir", str(data), "--json"]) == 0
    heading_csv = tmp_path / "heading.csv"
    args = ["replay", "--data-dir", str(data), "--method", "fused", "--out", str(heading_csv)]
    assert main([*args, "--declination", str(world.declination_deg)]) == 0
    assert len(read_heading_csv(heading_csv)) == len(replay)


def test_sigkill_keeps_every_committed_block_and_seq_continues(tmp_path: Path) -> None:
    import random

    rng = random.Random(4)
    data = tmp_path / "data"
    # A clean first run leaves the estimator's state behind; every restart restores it.
    proc = start_daemon(data, "--duration", "2")
    assert proc.wait(20) == 0, log_text(data)
    assert (data / "estimator-state.json").exists()
    committed = 0
    for i in range(3):
        proc = start_daemon(data)
        try:
            wait_status(proc, data, lambda s: s["ready"])
            time.sleep(rng.uniform(0.2, 1.2))
            s = read_status(data)
            committed = max(committed, s["storage"]["last_seq"] or 0)
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(5)
        seqs, _ = _frames(database_path(data))
        assert seqs == list(range(1, len(seqs) + 1))  # no hole, and numbering continued
        assert len(seqs) >= committed
        assert log_text(data).count('"state.restored"') == i + 1


def test_sensor_unplugged_and_replugged(tmp_path: Path) -> None:
    data = tmp_path / "data"
    proc = start_daemon(
        data,
        "--speed", "2",
        "--duration", "14",
        "--imu-fault", "34:unplug",
        "--imu-fault", "37:replug",
    )  # fmt: skip
    states = set()
    while proc.poll() is None:
        s = read_status(data)
        if s is not None and s.get("pid") == proc.pid:
            states.add(s["sensor"]["state"])
        time.sleep(0.05)
    assert proc.returncode == 0, log_text(data)
    s = read_status(data)
    assert "lost" in states
    assert s["sensor"]["state"] == "ok"
    assert s["sensor"]["outages"] == 1 and s["sensor"]["recoveries"] == 1
    assert s["sensor"]["unreadable_frames"] > 0
    assert any("sensor lost" in e["error"] for e in s["errors"])
    assert s["sensor"]["last_error"].startswith("sensor lost")
    text = log_text(data)
    assert text.count('"sensor.lost"') == 1  # logged once per outage
    with BlockStore.open(database_path(data), read_only=True) as store:
        t_last = max(b.t_last_s for b in store.iter_blocks())
    t0 = 1_700_000_000.0
    assert t_last - t0 > 40.0  # recording went on after the replug at 37 s
    assert s["estimate"]["t_unix_s"] - t0 > 40.0


def test_gps_silent_for_a_minute(tmp_path: Path) -> None:
    data = tmp_path / "data"
    proc = start_daemon(data, "--speed", "20", "--duration", "110", "--gps-fault", "40:silence:60")
    states = []
    while proc.poll() is None:
        s = read_status(data)
        if s is not None and s.get("pid") == proc.pid:
            states.append((s["sensor_time_s"], s["gps"]["state"]))
        time.sleep(0.05)
    assert proc.returncode == 0, log_text(data)
    s = read_status(data)
    silent = [t for t, st in states if st == "silent"]
    assert silent, states
    # Silent from ~40 s + gps_silence_s (3 s) until the fixes return at 100 s of the drive
    # (sensor time counts from the start at 30 s).
    assert min(silent) > 8.0 and max(silent) < 80.0
    assert s["gps"]["state"] == "ok" and s["gps"]["silences"] == 1
    assert log_text(data).count('"gps.silent"') == 1
    # The estimate went on through the silence.
    assert s["estimate"]["samples"] > 0.9 * s["acquisition"]["polls"]


def test_full_card_evicts_and_goes_on(tmp_path: Path) -> None:
    # Until the 256 KiB card has been full and a few blocks more went in: a fixed duration
    # made whether it filled depend on how many polls a loaded machine missed.
    data = tmp_path / "data"
    proc = start_daemon(data, "--rate-hz", "819.2", "--duration", "300", "--max-page-count", "64")
    try:
        full = wait_status(proc, data, lambda s: s["storage"]["blocks_evicted"] > 0, 120.0)
        after = full["storage"]["blocks_written"] + 10
        wait_status(proc, data, lambda s: s["storage"]["blocks_written"] >= after, 60.0)
    finally:
        code = stop(proc)
    assert code == 0, log_text(data)
    s = read_status(data)
    st = s["storage"]
    assert st["full_events"] > 0 and st["blocks_evicted"] > 0, st
    assert st["last_error"] and "full" in st["last_error"]
    # Estimation and heading records went on.
    assert s["estimate"]["samples"] > 0.9 * s["acquisition"]["polls"]
    assert s["outbox"]["records_written"] >= 8
    with BlockStore.open(database_path(data), read_only=True) as store:
        assert store.integrity_check() == "ok"
        assert store.verify_blocks() == []
        assert store.outbox_count() == s["outbox"]["records_written"]
        lo, hi = store.block_seq_range()
    assert lo > 1 and hi == st["last_seq"]
    assert not math.isnan(s["estimate"]["heading_deg"])


@pytest.mark.field
def test_sigkill_at_30_random_moments(tmp_path: Path) -> None:
    import random

    rng = random.Random(30)
    data = tmp_path / "data"
    committed = 0
    for _ in range(30):
        proc = start_daemon(data)
        try:
            wait_status(proc, data, lambda s: s["ready"])
            time.sleep(rng.uniform(0.0, 1.5))
            s = read_status(data)
            if s and s.get("pid") == proc.pid:
                committed = max(committed, s["storage"]["last_seq"] or 0)
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
        seqs, _ = _frames(database_path(data))
        assert seqs == list(range(1, len(seqs) + 1))
        assert len(seqs) >= committed


def test_sighup_reloads_live_settings(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    config = write_config(tmp_path, '[vehicle]\nid = "car-a"\n')
    proc = start_daemon(data, config=config)
    try:
        wait_status(proc, data, lambda s: s["ready"] and s["outbox"]["records_written"] >= 1)
        config.write_text(
            config.read_text().replace("car-a", "car-b") + "\n[imu]\nrate_hz = 100.0\n"
        )
        proc.send_signal(signal.SIGHUP)
        wait_status(proc, data, lambda s: s["vehicle"] == "car-b", timeout_s=10)
        s = read_status(data)
        assert s["acquisition"]["target_rate_hz"] == 240.0  # imu.* needs a restart
    finally:
        assert stop(proc) == 0
    assert '"daemon.reloaded"' in log_text(data) and "imu" in log_text(data)


def _hold_write_lock(db: Path) -> subprocess.Popen:
    """A real second process that takes SQLite's write lock on `db` and keeps it."""
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sqlite3, sys, time\n"
            f"c = sqlite3.connect({str(db)!r}, isolation_level=None)\n"
            "c.execute('BEGIN IMMEDIATE')\n"
            "print('locked', flush=True)\n"
            "time.sleep(600)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "locked"
    return holder


def test_records_wait_out_a_locked_database_and_none_is_lost(tmp_path: Path) -> None:
    data = tmp_path / "data"
    proc = start_daemon(data)
    try:
        wait_status(proc, data, lambda s: s["ready"] and s["outbox"]["records_written"] >= 2)
        holder = _hold_write_lock(database_path(data))
        try:
            wait_status(proc, data, lambda s: s["outbox"]["records_waiting"] >= 2, timeout_s=120)
        finally:
            holder.kill()
            holder.wait(5)
        s = wait_status(
            proc,
            data,
            lambda s: s["outbox"]["records_waiting"] == 0 and s["outbox"]["records_failed"] > 0,
            timeout_s=120,
        )
        written = s["outbox"]["records_written"]
        wait_status(proc, data, lambda s: s["outbox"]["records_written"] > written + 2)
    finally:
        assert stop(proc) == 0, log_text(data)
    final = read_status(data)
    assert final["outbox"]["records_lost"] == 0 and final["outbox"]["records_waiting"] == 0
    with BlockStore.open(database_path(data), read_only=True) as store:
        seqs = [e.record.seq for e in store.outbox_peek(100000)]
    # Every record, in order, no seq missing or twice.
    assert seqs == list(range(1, final["outbox"]["records_written"] + 1))


def test_sigterm_while_another_process_holds_the_database_stops_in_time(tmp_path: Path) -> None:
    # A real second process takes SQLite's write lock and keeps it: every write of the
    # daemon's storage thread waits out its busy timeout, blocks queue up behind it. The stop
    # must still end within the unit's TimeoutStopSec=10s.
    import sqlite3

    data = tmp_path / "data"
    proc = start_daemon(data, "--rate-hz", "819.2")
    holder = None
    try:
        wait_status(proc, data, lambda s: s["ready"] and s["outbox"]["records_written"] >= 2)
        holder = _hold_write_lock(database_path(data))
        wait_status(proc, data, lambda s: s["storage"]["backlog_blocks"] > 40, timeout_s=60.0)
    finally:
        t_term = time.monotonic()
        code = stop(proc, timeout_s=60.0)
        stop_s = time.monotonic() - t_term
        if holder is not None:
            holder.kill()
            holder.wait(5)
    log = log_text(data)
    assert stop_s < 10.0, f"SIGTERM took {stop_s:.1f} s (TimeoutStopSec=10s)\n{log[-3000:]}"
    assert code == 0, log[-3000:]
    assert "Traceback" not in log
    assert log.count('"storage.not_stored_at_stop"') == 1
    with sqlite3.connect(database_path(data)) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
