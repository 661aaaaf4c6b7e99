"""The event data recorder's store, its summary and the event outbox (storage.edr,
storage.event_outbox, gyrogate.event_rules), on real SQLite files."""

from __future__ import annotations

import math
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from gyrogate.bench.edr import resting_blocks
from gyrogate.event_rules import check_event, event_message
from gyrogate.record_rules import RecordInvalid
from gyrogate.records import ImuSeries
from gyrogate.settings import load_settings
from gyrogate.storage.edr import EdrRecorder, EdrSettings, EdrStore, edr_path, summarize_window
from gyrogate.storage.event_outbox import EventOutbox

G0 = 9.80665
AXES = ["+x", "+y", "+z"]


@pytest.fixture(scope="module")
def blocks():
    return resting_blocks(30)


def _series(rate_hz=1000.0, span_s=4.0, t_pulse=2.0, peak_g=5.0, width_s=0.08):
    t = 1_700_000_000.0 + np.arange(int(span_s * rate_hz)) / rate_hz
    a = np.tile([0.02, -0.01, -1.0], (len(t), 1))
    u = (t - (1_700_000_000.0 + t_pulse)) / width_s
    pulse = np.where((u >= 0) & (u <= 1), np.sin(np.pi * np.clip(u, 0, 1)), 0.0) * peak_g
    a[:, 0] -= pulse
    z = np.zeros_like(a)
    return ImuSeries(t, z, a, z.copy()), 1_700_000_000.0 + t_pulse


def test_summary_delta_v_of_a_half_sine_pulse():
    imu, t_trig = _series()
    s = summarize_window(imu, t_trig, at_trigger={"speed_mps": 14.0})
    expected = -5.0 * G0 * 0.08 * 2 / math.pi  # the half sine's integral
    m = s["max_delta_v"]
    assert m["longitudinal_mps"] == pytest.approx(expected, rel=0.01)
    assert abs(m["lateral_mps"]) < 0.01
    assert m["longitudinal_t_s"] == pytest.approx(0.08, abs=0.011)
    assert s["peak_g"] == pytest.approx(5.0, rel=0.01)
    assert s["trigger"]["speed_mps"] == 14.0
    dv = s["delta_v"]
    assert dv["step_s"] == 0.01
    assert dv["t_s"][0] == pytest.approx(-2.0) and dv["t_s"][-1] == pytest.approx(1.99)
    assert dv["longitudinal_mps"][dv["t_s"].index(0.0)] == pytest.approx(0.0, abs=1e-9)
    assert s["format"] == "gyrogate-edr-summary" and s["v"] == 1


def test_summary_gives_each_parts_own_rate(tmp_path):
    """A window as the daemon records it, 240 Hz up to the trigger's block and 819.2 Hz after:
    the summary's mean rate lies between, each part's rate is its own."""
    from gyrogate.bench.edr_uplink import frozen_window

    store, edr_id = frozen_window(tmp_path / "x.edr.sqlite", EdrSettings(pre_s=1.0, post_s=1.0))
    try:
        window = store.summary(edr_id)["window"]
    finally:
        store.close()
    # times near 1.7e9 s keep about 0.2 us: a spacing to a few parts in 1e5
    assert window["pre_rate_hz"] == pytest.approx(240.0, rel=1e-4)
    assert window["post_rate_hz"] == pytest.approx(819.2, rel=1e-4)
    assert 240.0 < window["rate_hz"] < 819.2


def test_summary_of_a_saturated_pulse_says_so():
    imu, t_trig = _series(peak_g=25.0)
    imu.accel_g[:] = np.clip(imu.accel_g, -18.0, 18.0)
    s = summarize_window(imu, t_trig)
    assert s["saturated"] and s["peak_g"] == pytest.approx(18.02, abs=0.05)
    assert not summarize_window(*_series())["saturated"]


def test_a_full_card_is_counted_and_logged_not_lost_in_a_thread(tmp_path, blocks):
    store = EdrStore.open(tmp_path / "edr.sqlite")
    jobs = []
    rec = EdrRecorder(store, EdrSettings(pre_s=1.0, post_s=0.5), 300, AXES,
                      lambda fn, *a: jobs.append((fn, a)))  # fmt: skip
    (pages,) = store._conn.execute("PRAGMA page_count").fetchone()
    store._conn.execute(f"PRAGMA max_page_count={pages + 2}")  # SQLITE_FULL on the next write
    for n, b in enumerate(blocks[:16]):
        rec.add_block(b.words, b.t_unix_s, (float(b.t_unix_s[0]), 6.0) if n == 10 else None)
    for fn, a in jobs:
        fn(*a)  # none raises: the job ends with the failure counted
    assert store.stats.write_failures == 1 and "full" in store.stats.last_failure
    assert store.stats.windows_made == 0 and store.windows() == []
    store.close()


def test_the_settings_are_an_edr_section():
    s = load_settings(EdrSettings, {"trigger_g": 6.0, "pre_s": 3.0})
    assert (s.trigger_g, s.pre_s, s.post_s) == (6.0, 3.0, 5.0)
    with pytest.raises(Exception, match="trigger_g"):
        load_settings(EdrSettings, {"trigger_g": 0.1})
    assert edr_path("/d/gyrogate.db") == Path("/d/gyrogate.db.edr.sqlite")


def _window(store, blocks, t=None):
    t = float(blocks[5].t_unix_s[0]) if t is None else t
    pairs = [(b.words, b.t_unix_s) for b in blocks[:10]]
    return store.begin_window(t, 5.0, pairs, gyro_range_dps=300, mounting=AXES)


def test_pre_window_is_committed_when_begin_returns(tmp_path, blocks):
    path = tmp_path / "g.db.edr.sqlite"
    store = EdrStore.open(path)
    edr_id = _window(store, blocks)
    # another connection sees it: it is on the disk, not in an open transaction
    other = sqlite3.connect(path)
    n, frames = other.execute(
        "SELECT COUNT(*), SUM(n_frames) FROM edr_block WHERE window_id=?", (edr_id,)
    ).fetchone()
    assert (n, frames) == (10, 400)
    store.append_post(edr_id, blocks[10].words, blocks[10].t_unix_s)
    assert other.execute("SELECT post_frames FROM edr_window").fetchone()[0] == 40
    other.close()
    imu = store.imu(edr_id)
    assert len(imu) == 440
    np.testing.assert_allclose(imu.accel_g.mean(axis=0), [0, 0, -1], atol=0.01)
    store.close()


def test_window_cut_off_reads_back_as_interrupted(tmp_path, blocks):
    path = tmp_path / "edr.sqlite"
    store = EdrStore.open(path)
    edr_id = _window(store, blocks)
    store.close()
    again = EdrStore.open(path)
    win = again.window(edr_id)
    assert win.state == "interrupted" and win.pre_frames == 400 and not win.acknowledged
    s = again.summary(edr_id)
    assert s["state"] == "interrupted" and s["window"]["frames"] == 400
    again.close()


def test_full_store_refuses_new_windows_and_keeps_unacknowledged(tmp_path, blocks, caplog):
    store = EdrStore.open(tmp_path / "edr.sqlite", EdrSettings(max_windows=2))
    first, second = _window(store, blocks), _window(store, blocks)
    assert _window(store, blocks) is None
    assert store.stats.windows_refused == 1
    assert "max_windows 2" in store.stats.last_refusal
    assert [w.id for w in store.windows()] == [first, second]
    assert store.acknowledge(first) and not store.acknowledge(first)
    third = _window(store, blocks)
    assert third is not None
    assert [w.acknowledged for w in store.windows()] == [True, False, False]
    store.close()


def test_acknowledged_windows_make_room_by_size(tmp_path, blocks):
    one = 10 * 40 * (24 + 8)
    store = EdrStore.open(tmp_path / "edr.sqlite", EdrSettings(max_bytes=one + 100))
    first = _window(store, blocks)
    assert _window(store, blocks) is None
    assert "max_bytes" in store.stats.last_refusal
    store.acknowledge(first)
    second = _window(store, blocks)
    assert [w.id for w in store.windows()] == [second]
    store.close()


def test_recorder_ring_is_bounded_and_freezes_pre_s(tmp_path, blocks):
    jobs = []
    store = EdrStore.open(tmp_path / "edr.sqlite")
    settings = EdrSettings(pre_s=1.0, post_s=0.5)
    rec = EdrRecorder(store, settings, 300, AXES, lambda fn, *a: jobs.append((fn, a)))
    for b in blocks[:20]:
        rec.add_block(b.words, b.t_unix_s)
    span = rec._ring[-1][1][-1] - rec._ring[0][1][0]
    assert span <= 1.0 + 40 / 240 and len(jobs) == 0  # nothing written before a trigger
    b = blocks[20]
    rec.add_block(b.words, b.t_unix_s, trigger=(float(b.t_unix_s[10]), 6.0))
    assert len(jobs) == 1 and rec.capture is not None
    for b in blocks[21:26]:
        rec.add_block(b.words, b.t_unix_s)
    assert rec.capture is None  # 0.5 s after the trigger: 3 blocks of 40 at 240 Hz
    for fn, a in jobs:
        fn(*a)
    (win,) = store.windows()
    assert win.state == "complete" and win.summary is not None
    t = store.imu(win.id).t_s
    assert t[0] <= win.trigger_t_unix_s - 1.0 and t[-1] >= win.trigger_t_unix_s + 0.5
    assert np.diff(t).max() < 1.5 / 240  # no block missing
    store.close()


def _event(**kw):
    e = {
        "kind": "impact",
        "start_s": 1_700_000_192.0,
        "end_s": 1_700_000_192.08,
        "peak_g": 5.1,
        "delta_v_mps": 2.5,
        "speed_before_mps": 16.7,
        "speed_after_mps": 16.6,
        "heading_deg": None,
        "lat_deg": 42.7,
        "lon_deg": 23.3,
        "saturated": False,
        "gps_checked": True,
    }
    e.update(kw)
    return e


def test_event_outbox_pending_ack_park_and_seq_survives(tmp_path):
    path = tmp_path / "edr.sqlite"
    box = EventOutbox.open(path)
    a = box.add("car-001", _event(), edr_id=3)
    b = box.add("car-001", _event(kind="braking", delta_v_mps=-14.0, peak_g=0.6))
    pending = box.pending()
    assert [i for i, _ in pending] == [a, b]
    for _, msg in pending:
        assert check_event(msg, expected_vehicle="car-001")["vehicle"] == "car-001"
    assert pending[0][1]["edr_id"] == 3 and pending[0][1]["seq"] == a
    box.park(b, "out_of_range: peak_g")
    assert [i for i, _ in box.pending()] == [a]
    assert box.ack([a]) == 1 and box.pending() == []
    assert box.count() == 1 and box.count(include_parked=False) == 0
    box.close()
    again = EventOutbox.open(path)
    assert again.add("car-001", _event()) > b  # a seq is never given twice
    again.close()


def test_next_batch_checks_parks_and_bounds(tmp_path):
    import json

    box = EventOutbox.open(tmp_path / "edr.sqlite")
    good = [box.add("car-001", _event(start_s=1_700_000_000.0 + n)) for n in range(5)]
    bad = box.add("car-001", _event(peak_g=1e6))
    late = box.add("car-001", _event())
    ids, payload = box.next_batch("car-001", max_bytes=100_000)
    assert ids == [*good, late]
    msgs = json.loads(payload)
    assert [m["seq"] for m in msgs] == ids and all(check_event(m) for m in msgs)
    assert box.count(include_parked=False) == 6  # the bad one parked, not offered
    one = len(json.dumps(msgs[0], separators=(",", ":")))
    ids, _ = box.next_batch("car-001", max_bytes=2 * one + 4)
    assert ids == good[:2]
    ids, payload = box.next_batch("car-002")  # under another vehicle's name: all refused
    assert ids == [] and payload == b"[]" and bad not in ids
    box.close()


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"kind": "crash"}, "out_of_range"),
        ({"t": "2023-11-14T22:16:32"}, "bad_time"),
        ({"peak_g": "5"}, "wrong_type"),
        ({"delta_v_mps": 1e9}, "out_of_range"),
        ({"v": 2}, "unknown_version"),
        ({"vehicle": "bad id"}, "bad_vehicle"),
        ({"edr_id": 0}, "out_of_range"),
        ({"saturated": 1}, "wrong_type"),
    ],
)
def test_check_event_refuses(change, reason):
    msg = event_message("car-001", 1, _event())
    check_event(msg)
    msg.update(change)
    with pytest.raises(RecordInvalid) as err:
        check_event(msg)
    assert err.value.reason == reason


def test_check_event_missing_field_and_vehicle_mismatch():
    msg = event_message("car-001", 1, _event())
    with pytest.raises(RecordInvalid, match="vehicle_mismatch"):
        check_event(msg, expected_vehicle="car-002")
    del msg["peak_g"]
    with pytest.raises(RecordInvalid, match="missing_field"):
        check_event(msg)
