"""The record policy in the daemon: `gyrogate run --sim paper10` as a real process on the
emulators, the records it saved to the outbox against the scenario's true turns."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gyrogate.storage import BlockStore
from gyrogate.storage.recording import database_path

# The start of paper10: 5 s at rest, 320 m straight, a lane change there and back, the first
# right-hand corner (at ~50 s), 390 m straight, then the light.
DURATION_S = 85.0


def run_sim(tmp: Path, records_toml: str) -> tuple[list, dict]:
    data = tmp / "data"
    cfg = tmp / "sim.toml"
    cfg.write_text("[daemon]\nstatus_interval_s = 0.2\n" + records_toml, encoding="utf-8")
    cmd = [sys.executable, "-m", "gyrogate", "run", "--sim", "paper10", "--quiet"]
    cmd += ["--data-dir", str(data), "--sim-config", str(cfg), "--speed", "5"]
    cmd += ["--duration", str(DURATION_S)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    status = json.loads((data / "status.json").read_text(encoding="utf-8"))
    with BlockStore.open(database_path(data), read_only=True) as store:
        return store.heading_records(), status


def true_turns(t0_unix_s: float, t_end_s: float) -> list[tuple[float, float]]:
    """(start, end) Unix s of each span where the true heading turns faster than 10 deg/s."""
    from gyrogate.sim.world import World

    world = World.from_scenario("paper10")
    t = np.arange(0.0, t_end_s, 0.1)
    heading = np.unwrap(world.truth.at(t, ["heading_rad"])[:, 0])
    rate_dps = np.abs(np.degrees(np.gradient(heading, t)))
    turning = rate_dps > 10.0
    edges = np.flatnonzero(np.diff(turning.astype(int)))
    spans = []
    start = None
    for i in edges:
        if not turning[i]:
            start = t[i + 1]
        elif start is not None:
            spans.append((t0_unix_s + start, t0_unix_s + t[i]))
            start = None
    return spans


@pytest.mark.slow
def test_the_policy_keeps_few_records_on_the_straight_and_one_in_every_turn(tmp_path: Path):
    from gyrogate.sim.scenario import load_scenario

    records, status = run_sim(tmp_path, "")
    policy = status["outbox"]["policy"]
    assert policy["policy"] == "tracker"
    assert policy["saved"] == len(records) == status["outbox"]["records_written"]
    # About 80 candidates (one per sensor second); the straights keep only a handful.
    assert policy["candidates"] >= 60
    assert len(records) <= policy["candidates"] / 4
    t = np.array([r.t_unix_s for r in records])
    scenario = load_scenario("paper10")
    turns = true_turns(scenario.gps.t0_unix_s, DURATION_S)
    assert turns, "the drive has a corner within the run"
    for start, end in turns:
        assert np.any((t >= start - 1.0) & (t <= end + 1.0)), (start, end, t)
    assert policy["reasons"].get("angle", 0) >= len(turns)


@pytest.mark.slow
def test_every_second_keeps_one_record_per_second_of_sensor_time(tmp_path: Path):
    records, status = run_sim(tmp_path, '[records]\npolicy = "every_second"\n')
    policy = status["outbox"]["policy"]
    assert policy["saved"] == policy["candidates"] == len(records)
    # One record per second of sensor time (the first sample at or after each whole second:
    # a loaded host's late samples move it by some ms and may leave a gap), never two a second.
    t = np.array([r.t_unix_s for r in records])
    assert len(records) >= 60 and np.median(np.diff(t)) == pytest.approx(1.0, abs=0.01)
    assert len(np.unique(np.floor(t))) == len(t)
