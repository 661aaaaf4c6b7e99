"""The fused estimator on the simulated scenarios and on the real VN-100 town drive.

These pin the accuracy the estimator has, on the scenario's own seed and a fresh one: simulated
drives against truth, with limits close to the measured figures (from 15 s: 0.12 / 0.14 deg RMS
and 0.43 / 0.48 deg max on paper10 with its own seed and seed 7; within 1 deg from 10.2 s on)
so that a regression fails instead of hiding under the product's looser promise (RMS 0.7, max
2.5 deg, 1 deg within 20 s); the town drive under the masked-GPS protocol against the VN-100's
own AHRS.
"""

from __future__ import annotations

import numpy as np
import pytest

from gyrogate.estimator.api import EstimatorContext, run_method
from gyrogate.estimator.fused import FusedEstimator

pytestmark = pytest.mark.slow


def _angle_err(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a - b + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize(("scenario", "seed"), [("paper10", None), ("paper10", 7)])
def test_simulated_drive_within_targets(scenario: str, seed: int | None) -> None:
    world_mod = pytest.importorskip("gyrogate.sim.world")
    drive_mod = pytest.importorskip("gyrogate.sim.drive")
    world = world_mod.World.from_scenario(scenario, seed)
    drive = drive_mod.generate_drive(world)
    context = EstimatorContext(world.declination_deg, world.field_norm_gauss, world.dip_deg)
    est = FusedEstimator(context)
    out = run_method(est, drive.imu, drive.gps, context)
    t_truth = drive.truth["t"]
    truth = np.interp(
        out.t_s - out.t_s[0],
        t_truth - t_truth[0],
        np.unwrap(drive.truth["heading_deg"], period=360.0),
    )
    rel = out.t_s - out.t_s[0]
    err = _angle_err(out.heading_deg, truth)
    assert np.abs(err[rel > 12.0]).max() < 1.0  # the start-up is over
    settled = err[rel > 15.0]
    assert np.sqrt(np.mean(settled * settled)) < 0.2
    assert np.abs(settled).max() < 0.7
    # The learned biases follow the truth's (which drifts with temperature).
    true_bias = np.column_stack([drive.truth[f"bias_{a}_dps"] for a in "xyz"])[-1]
    np.testing.assert_allclose(out.bias_dps[-1, 2], true_bias[2], atol=0.02)


def test_town_drive_masked_gps_beats_the_vn100() -> None:
    drives = pytest.importorskip("gyrogate.bench.drives")
    compare = pytest.importorskip("gyrogate.bench.compare")
    data_dir = drives.default_data_dir()
    if not (data_dir / "town_imu.csv").is_file():
        # Only a missing recording skips: a loader bug must fail the test.
        pytest.skip(f"VN-100 town drive not in {data_dir} (set GYROGATE_VN100_DIR)")
    drive = drives.town_drive(data_dir)
    out = run_method("fused", drive.imu, drive.gps_fed, EstimatorContext(declination_deg=None))
    ours = compare.score_series(drive, out)
    vn100 = compare.score_series(drive, drive.recorded_peers["vn100"])
    assert ours.samples > 100
    assert ours.rms_deg < vn100.rms_deg
