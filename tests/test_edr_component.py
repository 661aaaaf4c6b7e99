"""The EDR component fed the ADIS16405 emulator's raw blocks of the events5 kerb strike and
minor collision (sim.pulsed), with a real storage thread and real SQLite files; and the
power loss after a crash: a process killed with SIGKILL right after the trigger."""

from __future__ import annotations

import concurrent.futures
import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from _edr_blocks import EmulatedCar

from gyrogate.cli import main
from gyrogate.daemon.edr_component import EdrComponent
from gyrogate.event_rules import check_event
from gyrogate.storage.edr import EdrSettings, EdrStore
from gyrogate.storage.event_outbox import EventOutbox

HERE = Path(__file__).parent


def _run(tmp_path, t_start_s, t_stop_s, settings):
    """Blocks from t_start_s to t_stop_s of events5 through an EdrComponent whose writes run
    on a single storage thread, as in the daemon."""
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="storage")
    path = tmp_path / "gyrogate.db.edr.sqlite"
    store = pool.submit(EdrStore.open, path, settings).result()
    outbox = pool.submit(EventOutbox.open, path).result()
    seen, committed, rates = [], [], []
    car = EmulatedCar("events5", t_start_s=t_start_s)
    comp = EdrComponent(
        vehicle="car-001",
        gyro_range_dps=car.gyro_range_dps,
        mounting=car.imu.mounting,
        run_in_storage=pool.submit,
        edr_settings=settings,
        store=store,
        outbox=outbox,
        on_event=seen.append,
        on_pre_committed=committed.append,
        request_rate=rates.append,
        heading_deg=lambda: 270.0,
    )
    for block, fixes in car.blocks(t_stop_s):
        for f in fixes:
            comp.add_fix(f)
        comp.add_block(block)
    comp.flush()
    windows = pool.submit(store.windows).result()
    pending = pool.submit(outbox.pending).result()
    summaries = [pool.submit(store.summary, w.id).result() for w in windows]
    pool.submit(store.close).result()
    pool.submit(outbox.close).result()
    pool.shutdown()
    return comp, seen, committed, rates, windows, pending, summaries, car


def test_minor_collision_freezes_a_window_and_queues_the_event(tmp_path):
    settings = EdrSettings(pre_s=2.0, post_s=2.0)
    comp, seen, committed, rates, windows, pending, summaries, car = _run(
        tmp_path, 189.0, 198.0, settings
    )
    (impact,) = [e for e in seen if e.kind == "impact"]
    assert impact.peak_g == pytest.approx(5.0, rel=0.1)
    (win,) = windows
    assert committed == [win.id] and rates == [819.2, None]
    t0 = car.t0_unix_s
    assert win.trigger_t_unix_s == pytest.approx(t0 + 192.0, abs=0.05)
    assert win.state == "complete" and win.event["kind"] == "impact"
    s = summaries[0]
    assert s["window"]["pre_s"] >= 2.0 and s["window"]["post_s"] >= 2.0
    # the pulse: 5 g for 80 ms, mostly backwards (delta-v of the event, docs/events.md)
    m = s["max_delta_v"]
    assert m["resultant_mps"] == pytest.approx(impact.delta_v_mps, rel=0.15)
    assert m["longitudinal_mps"] < -2.0 and m["resultant_t_s"] <= 0.3
    assert s["trigger"]["speed_mps"] == pytest.approx(16.7, abs=1.0)
    assert s["trigger"]["heading_deg"] == 270.0
    assert s["trigger"]["lat_deg"] is not None
    (msg,) = [m for _, m in pending if m["kind"] == "impact"]
    assert msg["edr_id"] == win.id
    assert check_event(msg, expected_vehicle="car-001")["kind"] == "impact"
    assert comp.status()["edr"]["windows_made"] == 1


def test_kerb_strike_is_an_impact_event_but_not_a_crash(tmp_path):
    settings = EdrSettings(pre_s=1.0, post_s=1.0)
    comp, seen, committed, rates, windows, pending, _, _ = _run(tmp_path, 120.0, 126.0, settings)
    assert [e.kind for e in seen] == ["impact"]
    assert seen[0].peak_g == pytest.approx(3.5, rel=0.1)
    assert windows == [] and committed == [] and rates == []
    assert [m["edr_id"] for _, m in pending] == [None]
    assert comp.status()["triggers"] == 0


def test_an_event_the_file_refuses_waits_and_goes_in_with_the_next(tmp_path):
    from gyrogate.drivers.adis16405.mounting import Mounting
    from gyrogate.estimator.events import DrivingEvent

    box = EventOutbox.open(tmp_path / "edr.sqlite")
    comp = EdrComponent(vehicle="car-001", gyro_range_dps=300,
                        mounting=Mounting.parse(["+x", "+y", "+z"]),
                        run_in_storage=lambda fn, *a: fn(*a), outbox=box)  # fmt: skip
    ev = DrivingEvent("braking", 1_700_000_000.0, 1_700_000_002.0, 0.5, -9.0)
    box._conn.execute("PRAGMA query_only=ON")  # every write refused, as by a failing card
    comp._emit([ev])
    assert comp.status()["events_waiting"] == 1 and comp.queue_failures == 1
    assert box.count() == 0
    box._conn.execute("PRAGMA query_only=OFF")
    comp._emit([DrivingEvent("impact", 1_700_000_010.0, 1_700_000_010.05, 3.0, 0.6)])
    assert [m["kind"] for _, m in box.pending()] == ["braking", "impact"]
    assert comp.status()["events_waiting"] == 0 and comp.events_lost == 0
    box.close()


def test_a_restart_with_the_saved_state_finds_the_same_events():
    """Stopped after the kerb strike's pulse, while its event waits for the fix after it,
    and started again with the state saved then: the same impact as without the stop."""

    def component(car):
        return EdrComponent(
            vehicle="car-001",
            gyro_range_dps=car.gyro_range_dps,
            mounting=car.imu.mounting,
            run_in_storage=lambda fn, *a: fn(*a),
        )

    def run(comp, feed):
        out = []
        for block, fixes in feed:
            for f in fixes:
                comp.add_fix(f)
            out += comp.add_block(block)
        return out

    whole_car, split_car = EmulatedCar("events5", 120.0), EmulatedCar("events5", 120.0)
    expected = run(component(whole_car), whole_car.blocks(126.0))
    feed = list(split_car.blocks(126.0))
    cut = next(i for i, (b, _) in enumerate(feed) if b.t_unix_s[0] > split_car.t0_unix_s + 122.05)
    first = component(split_car)
    events = run(first, feed[:cut])
    saved = json.loads(json.dumps(first.get_state()))
    assert events == [] and saved["events"]["waiting"]  # the impact, waiting for its fix
    second = component(split_car)
    second.set_state(saved)
    events += run(second, feed[cut:])
    assert [e.kind for e in expected] == ["impact"]
    assert [e.to_dict() for e in events] == [e.to_dict() for e in expected]


def test_window_survives_sigkill_right_after_the_trigger(tmp_path, capsys):
    path = tmp_path / "gyrogate.db.edr.sqlite"
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "_edr_crash.py"), str(path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("PRE_COMMITTED"), line
        edr_id = int(line.split()[1])
        for n in (1, 2, 3):  # three post-trigger blocks, each committed, then the power goes
            proc.stdin.write("\n")
            proc.stdin.flush()
            assert proc.stdout.readline().strip() == f"POST_COMMITTED {n}"
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # read-only, as the command opens it (the daemon could still be running): as it was left
    assert main(["edr", "list", "--db", str(path)]) == 0
    listed = capsys.readouterr().out.splitlines()[2].split()
    assert listed[0] == str(edr_id) and listed[-4:] == ["capturing", "-", "-", "no"]
    store = EdrStore.open(path)
    win = store.window(edr_id)
    assert win.state == "interrupted"  # reopened by its writer: the capture did not end
    blocks = store.blocks(edr_id)  # every checksum good
    phases = [p for p, _, _ in blocks]
    assert phases.count("post") == 3 and win.post_frames == 120
    t = np.concatenate([t for _, _, t in blocks])
    # the frozen pre-trigger window: from pre_s (2 s) before the trigger, no block missing
    assert t[0] <= win.trigger_t_unix_s - 2.0
    assert np.diff(t).max() < 1.5 / 240
    s = store.summary(edr_id)
    assert s["max_delta_v"]["resultant_mps"] > 2.0
    store.close()
