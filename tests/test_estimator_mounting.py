"""The fused estimator's online mounting alignment on simulated town drives.

Seeds: 211-214 are fresh (the alignment was tuned on 30 and 7; the bench scores 101-105).
Each drive is city30's town receiver and roads with the IMU mounted as the test says.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np
import pytest

from gyrogate.bench.mounting import run_blocks
from gyrogate.estimator.api import EstimatorContext
from gyrogate.estimator.fused import FusedEstimator
from gyrogate.estimator.mounting import (
    rotation_angle_deg,
    rotation_error_deg,
    rotation_from_rpy,
    rpy_from_rotation,
)


def _drive(seed: int, duration_s: float, **imu: Any) -> tuple[Any, EstimatorContext]:
    from gyrogate.sim.drive import generate_drive
    from gyrogate.sim.scenario import load_scenario
    from gyrogate.sim.world import World

    sc = load_scenario("city30", seed=seed)
    sc = dataclasses.replace(sc, duration_s=duration_s, imu=dataclasses.replace(sc.imu, **imu))
    world = World(sc)
    ctx = EstimatorContext(world.declination_deg, world.field_norm_gauss, world.dip_deg)
    return generate_drive(world, 100.0), ctx


def _run(est: FusedEstimator, drive: Any, at_s: tuple[float, ...] = ()) -> tuple[Any, dict]:
    return run_blocks(est, drive.imu, drive.gps, at_s)


def _errors(out: Any, drive: Any) -> np.ndarray:
    return (out.heading_deg - drive.truth["heading_deg"] + 180.0) % 360.0 - 180.0


def _axis_error(status: dict, rpy: tuple[float, float, float]) -> np.ndarray:
    r = rotation_from_rpy(status["roll_deg"], status["pitch_deg"], status["yaw_deg"])
    return rotation_error_deg(r, rotation_from_rpy(*rpy))


@pytest.mark.parametrize("rpy", [(0.0, 0.0, 0.0), (180.0, 0.0, 30.0), (20.0, -80.0, 250.0)])
def test_rotation_round_trip(rpy: tuple[float, float, float]) -> None:
    r = rotation_from_rpy(*rpy)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    back = rotation_from_rpy(*rpy_from_rotation(r))
    assert rotation_angle_deg(back, r) < 1e-6
    # A small error about each axis reads back as that axis's error.
    tilted = rotation_from_rpy(0.5, 0.0, 0.0) @ r
    np.testing.assert_allclose(rotation_error_deg(tilted, r), (0.5, 0.0, 0.0), atol=1e-6)


@pytest.mark.slow
def test_upside_down_and_turned_30_deg_is_learned_within_1_deg() -> None:
    rpy = (180.0, 0.0, 30.0)
    drive, ctx = _drive(211, 360.0, mount_rpy_deg=list(rpy))
    out, status = _run(FusedEstimator(ctx), drive, (180.0,))
    st = status[180.0]
    assert st["learned"]
    assert np.abs(_axis_error(st, rpy)).max() < 1.0, st
    given, _ = _run(FusedEstimator(dataclasses.replace(ctx, mounting_rpy_deg=rpy)), drive)
    t = drive.imu.t_s - drive.imu.t_s[0]
    after = t >= 180.0
    rms = float(np.sqrt(np.mean(_errors(out, drive)[after] ** 2)))
    rms_given = float(np.sqrt(np.mean(_errors(given, drive)[after] ** 2)))
    assert rms <= 1.1 * rms_given, (rms, rms_given)
    # Before it is learned the heading's sigma says how far it may be off.
    early = (t >= 10.0) & (t < 180.0)
    within = np.abs(_errors(out, drive)[early]) <= 2.0 * out.heading_sigma_deg[early]
    assert within.mean() >= 0.95


@pytest.mark.slow
def test_knocked_loose_is_found_and_relearned() -> None:
    before, after = (0.0, 0.0, 0.0), (10.0, -5.0, 40.0)
    drive, ctx = _drive(
        212, 480.0, remount_t_s=200.0, remount_rpy_deg=list(after), mount_rpy_deg=list(before)
    )
    est = FusedEstimator(ctx)
    out, status = _run(est, drive, (190.0, 470.0))
    assert status[190.0]["changes"] == 0
    assert status[470.0]["changes"] == 1
    assert est.counts["mount_changes"] == 1
    assert np.abs(_axis_error(status[470.0], after)).max() < 1.0, status[470.0]
    t = drive.imu.t_s - drive.imu.t_s[0]
    late = t >= 200.0
    within = np.abs(_errors(out, drive)[late]) <= 2.0 * out.heading_sigma_deg[late]
    assert within.mean() >= 0.95


@pytest.mark.slow
def test_a_given_mounting_is_checked_against_the_learned_one() -> None:
    rpy = (0.0, 90.0, 0.0)  # on its side
    drive, ctx = _drive(213, 240.0, mount_rpy_deg=list(rpy))
    right = FusedEstimator(dataclasses.replace(ctx, mounting_rpy_deg=rpy))
    wrong = FusedEstimator(dataclasses.replace(ctx, mounting_rpy_deg=(0.0, 90.0, 12.0)))
    _run(right, drive)
    _run(wrong, drive)
    ok, bad = right.mounting_status(), wrong.mounting_status()
    assert ok["given"] and ok["learned"] and not ok["disagrees"]
    assert bad["learned"] and bad["disagrees"] and bad["disagree_deg"] > 5.0


@pytest.mark.slow
def test_state_restored_mid_learning_goes_on_the_same() -> None:
    drive, ctx = _drive(214, 200.0, mount_rpy_deg=[-30.0, 15.0, 200.0])
    ref, _ = _run(FusedEstimator(ctx), drive)
    split = 9013
    imu, gps = drive.imu, drive.gps
    first = FusedEstimator(ctx)
    _run(
        first,
        dataclasses.replace(
            drive, imu=imu.slice(0, split), gps=gps.between(-np.inf, imu.t_s[split])
        ),
    )
    saved = json.loads(json.dumps(first.get_state(), allow_nan=False))
    assert "mounting" in saved and "mount_r" in saved
    second = FusedEstimator(ctx)
    second.set_state(saved)
    out, _ = run_blocks(second, imu.slice(split, len(imu)), gps, resume=True)
    diff = (out.heading_deg - ref.heading_deg[split:] + 180.0) % 360.0 - 180.0
    assert np.abs(diff).max() < 1e-6


def test_a_state_that_is_not_a_rotation_is_refused() -> None:
    from gyrogate.estimator.api import InvalidStateError

    est = FusedEstimator(EstimatorContext())
    state = est.get_state()
    state["mount_r"] = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    with pytest.raises(InvalidStateError, match="mount_r"):
        FusedEstimator(EstimatorContext()).set_state(state)


def test_a_bad_learner_state_is_refused_before_any_of_it_is_used() -> None:
    from gyrogate.estimator.api import InvalidStateError

    est = FusedEstimator(EstimatorContext())
    state = json.loads(json.dumps(est.get_state()))
    state["mounting"]["sum_f"] = [math.nan, 0.0, 0.0]
    before = json.dumps(est.get_state())
    with pytest.raises(InvalidStateError, match=r"mounting\.sum_f"):
        est.set_state(state)
    assert json.dumps(est.get_state()) == before
