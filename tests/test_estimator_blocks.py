"""Every method gives the same output fed in blocks as fed one sample at a time, and a state
saved between blocks (through JSON) continues identically."""

import importlib
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from gyrogate.estimator.api import METHODS, EstimatorContext, make_estimator, run_method
from gyrogate.records import GpsSeries, HeadingSeries

sys.path.insert(0, str(Path(__file__).parent))
from _estimator_drive import DECLINATION_DEG, make_drive

CTX = EstimatorContext(declination_deg=DECLINATION_DEG)


def _available(method: str) -> bool:
    module = METHODS[method].split(":")[0]
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def _params(method: str) -> dict:
    # Short calibration so that the paper's loops run inside this short drive.
    return {"static_samples": 200} if method in ("static", "paper") else {}


@pytest.fixture(scope="module")
def drive():
    d = make_drive(
        duration_s=40.0,
        rate_hz=50.0,
        gyro_bias_dps=(0.2, -0.1, 0.4),
        gyro_noise_dps=0.2,
        mag_noise_gauss=0.002,
        mag_loss=(20.0, 24.0),
    )
    # jitter and one gap in the timestamps, GPS fixes at 1 Hz
    rng = np.random.default_rng(5)
    d.imu.t_s = d.imu.t_s + rng.uniform(0, 0.004, len(d.imu))
    d.imu.t_s[1500:] += 2.0
    tg = np.arange(d.imu.t_s[0], d.imu.t_s[-1], 1.0)
    n = len(tg)
    d.gps = GpsSeries(
        tg, np.full(n, 42.7), np.full(n, 23.3), np.full(n, 12.0), np.full(n, 10.0), np.ones(n, bool)
    )
    return d


def _assert_same(a: HeadingSeries, b: HeadingSeries) -> None:
    for name in ("t_s", "heading_deg", "pitch_deg", "roll_deg", "bias_dps", "heading_sigma_deg"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("method", list(METHODS))
def test_blocks_equal_samples(method, drive):
    if not _available(method):
        pytest.skip(f"{METHODS[method]} does not exist yet")
    one = run_method(method, drive.imu, drive.gps, CTX, block_frames=1, **_params(method))
    forty = run_method(method, drive.imu, drive.gps, CTX, block_frames=40, **_params(method))
    odd = run_method(method, drive.imu, drive.gps, CTX, block_frames=333, **_params(method))
    _assert_same(one, forty)
    _assert_same(one, odd)
    assert len(one) == len(drive.imu)
    assert np.all((one.heading_deg >= 0.0) & (one.heading_deg < 360.0))


@pytest.mark.parametrize("method", list(METHODS))
def test_state_round_trip_through_json(method, drive):
    if not _available(method):
        pytest.skip(f"{METHODS[method]} does not exist yet")
    whole = run_method(method, drive.imu, drive.gps, CTX, block_frames=40, **_params(method))
    cut = 1240  # mid-drive, after calibration, before the gap
    first = make_estimator(method, CTX, **_params(method))
    head = run_method(
        first, drive.imu.slice(0, cut), drive.gps.between(-np.inf, drive.imu.t_s[cut])
    )
    state = json.loads(json.dumps(first.get_state()))
    second = make_estimator(method, CTX, **_params(method))
    second.set_state(state)
    tail = run_method(
        second, drive.imu.slice(cut, len(drive.imu)), drive.gps.between(drive.imu.t_s[cut], np.inf)
    )
    _assert_same(whole, HeadingSeries.concatenate([head, tail]))
