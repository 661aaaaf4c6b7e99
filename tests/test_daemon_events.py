"""The daemon runs the driving events and the event data recorder: GatewayService in-process on
the emulators of events5 (the ADIS16405 emulator with the scenario's pulses), real storage
thread and SQLite files; the minor collision gives an impact event and one frozen window,
in status, in the event outbox and in `gyrogate edr list`, and the detector's state file. The
window's post-trigger part is polled at the sensor's 819.2 Hz; the database keeps 240 Hz."""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from gyrogate.app.config import GatewaySettings
from gyrogate.cli import main
from gyrogate.daemon.driving_events import EVENTS_STATE_NAME
from gyrogate.daemon.service import GatewayService
from gyrogate.daemon.status import read_status
from gyrogate.drivers.adis16405 import registers as r
from gyrogate.drivers.adis16405.settings import ImuSettings
from gyrogate.storage.blockstore import BlockStore
from gyrogate.storage.edr import EdrSettings, EdrStore, edr_path
from gyrogate.storage.event_outbox import EventOutbox
from gyrogate.storage.recording import database_path

sys.path.insert(0, str(Path(__file__).parent))

from _sim_service import run_sim_service

# events5: the minor collision (5 g for 80 ms) at 192 s of the drive
COLLISION_T_S = 192.0


def _run(tmp_path: Path, start_s: float, duration_s: float) -> GatewayService:
    s = GatewaySettings(edr=EdrSettings(pre_s=2.0, post_s=2.0))
    return run_sim_service(tmp_path, s, "events5", start_s=start_s, duration_s=duration_s)


def test_minor_collision_gives_an_event_and_a_window_in_status_and_edr_list(
    tmp_path: Path, capsys
) -> None:
    # sensor time, not wall time, ends the run: 4 s before the collision to 6 s after it
    svc = _run(tmp_path, COLLISION_T_S - 4.0, 10.0)
    assert svc.exit_code == 0
    ev = read_status(tmp_path)["events"]
    assert ev["enabled"] and ev["events"].get("impact") == 1
    assert ev["triggers"] == 1 and ev["edr"]["windows_made"] == 1
    assert ev["edr"]["windows_refused"] == 0 and ev["edr"]["write_failures"] == 0
    assert ev["queue_failures"] == 0 and ev["storage_job_failures"] == 0

    outbox = EventOutbox.open(edr_path(database_path(tmp_path)))
    try:
        (impact,) = [m for _, m in outbox.pending() if m["kind"] == "impact"]
    finally:
        outbox.close()
    assert impact["edr_id"] == 1 and impact["vehicle"] == svc.settings.vehicle.id
    assert 4.0 < impact["peak_g"] < 6.0

    assert main(["edr", "list", "--db", str(database_path(tmp_path))]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("1 windows in")
    first = out[2].split()
    assert first[0] == "1" and first[2] == "impact" and first[-4] == "complete"

    # the post-trigger part at the sensor's 819.2 Hz, the rest (and the database) at 240 Hz
    acq = read_status(tmp_path)["acquisition"]
    assert acq["rate_switches"] == 2 and acq["poll_rate_hz"] == 240.0
    edr = EdrStore.open(edr_path(database_path(tmp_path)), EdrSettings())
    try:
        parts = edr.blocks(1)
    finally:
        edr.close()
    spacing = {
        phase: np.median(np.diff(np.concatenate([t for p, _, t in parts if p == phase])))
        for phase in ("pre", "post")
    }
    assert spacing["pre"] == pytest.approx(1 / 240, rel=0.05)
    assert spacing["post"] == pytest.approx(1 / 819.2, rel=0.05)
    store = BlockStore.open(database_path(tmp_path))
    try:
        db_blocks = list(store.iter_blocks())
    finally:
        store.close()
    t_db = np.concatenate([b.t_s for b in db_blocks])
    w_db = np.concatenate([b.words for b in db_blocks])
    t_post = np.concatenate([t for p, _, t in parts if p == "post"])
    w_post = np.concatenate([w for p, w, _ in parts if p == "post"])
    fast = t_post[t_post > t_post[0] + 0.5]  # mostly past the blocks queued before the switch
    during = (t_db >= fast[0]) & (t_db <= fast[-1])
    assert during.sum() > 10
    # every database frame then is one of the recorder's polls, bit for bit ...
    idx = np.searchsorted(t_post, t_db[during])
    assert np.array_equal(t_post[idx], t_db[during])
    assert np.array_equal(w_post[idx], w_db[during])
    # ... at most one per 240 Hz period, and none skipped: between two database frames no
    # poll came two periods or more after the first (it would have been kept)
    kept = t_db[during]
    assert len(kept) <= (kept[-1] - kept[0]) * 240 + 2
    for a, b in itertools.pairwise(kept):
        assert not ((fast >= a + 2 / 240) & (fast < b)).any(), (a, b)

    state = json.loads((tmp_path / EVENTS_STATE_NAME).read_text())
    assert state["version"] == 1 and "events" in state["state"]
    assert main(["status", "--run-dir", str(tmp_path)]) in (0, 1)
    assert "events impact 1" in capsys.readouterr().out


def test_a_sensor_configured_to_sample_slower_samples_at_819_2_hz_for_the_capture(
    tmp_path: Path,
) -> None:
    """imu.sample_rate_hz 102.4 polled at 100 Hz: for the post-trigger part the sensor is set
    to 819.2 Hz and polled at it (every poll a new sample), and set back after."""
    s = GatewaySettings(
        edr=EdrSettings(pre_s=2.0, post_s=2.0),
        imu=ImuSettings(rate_hz=100.0, sample_rate_hz=102.4),
    )
    svc = run_sim_service(tmp_path, s, "events5", start_s=COLLISION_T_S - 4.0, duration_s=8.0)
    assert svc.exit_code == 0
    acq = read_status(tmp_path)["acquisition"]
    assert acq["rate_switches"] == 2 and acq["rate_change_failures"] == 0
    edr = EdrStore.open(edr_path(database_path(tmp_path)), EdrSettings())
    try:
        parts = edr.blocks(1)
    finally:
        edr.close()
    post = np.concatenate([w for p, w, _ in parts if p == "post"])
    t_post = np.concatenate([t for p, _, t in parts if p == "post"])
    assert np.median(np.diff(t_post)) == pytest.approx(1 / 819.2, rel=0.05)
    new_data = (post[:, 1] & r.FLAG_ND) != 0  # XGYRO_OUT's ND flag: a new sample
    # sampling at 102.4 Hz, at most 1 poll in 8 would find a new sample
    assert new_data.mean() > 0.5
    assert acq["sensor_sample_rate_hz"] == pytest.approx(102.4, rel=0.01)  # set back


def test_a_stop_in_the_middle_of_a_capture_sets_the_sensor_back(tmp_path: Path) -> None:
    """The run ends 1 s into a 2 s post-trigger part: the sensor, set to 819.2 Hz for it, is
    set back to its configured 102.4 Hz by the stop."""
    s = GatewaySettings(
        edr=EdrSettings(pre_s=2.0, post_s=2.0),
        imu=ImuSettings(rate_hz=100.0, sample_rate_hz=102.4),
    )
    svc = run_sim_service(tmp_path, s, "events5", start_s=COLLISION_T_S - 3.0, duration_s=4.0)
    assert svc.exit_code == 0
    status = read_status(tmp_path)
    assert status["events"]["edr"]["windows_made"] == 1
    acq = status["acquisition"]
    assert acq["rate_switches"] >= 1 and acq["rate_change_failures"] == 0
    assert acq["sensor_sample_rate_hz"] == pytest.approx(102.4, rel=0.01)


def test_a_bad_events_state_is_set_aside_and_the_detector_starts_fresh(tmp_path: Path) -> None:
    (tmp_path / EVENTS_STATE_NAME).write_text('{"version": 1, "state": {"events": 3}}')
    svc = _run(tmp_path, 30.0, 2.0)
    assert svc.exit_code == 0
    restore = read_status(tmp_path)["events"]["state"]
    assert restore["restored"] is False and restore["set_aside"]
    assert Path(restore["set_aside"]).exists()
    # the fresh detector's state was saved at the stop, and is taken at the next start
    _run(tmp_path, 40.0, 2.0)
    assert read_status(tmp_path)["events"]["state"]["restored"] is True
