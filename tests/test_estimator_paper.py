"""The baselines and the paper's method on synthetic drives with known truth."""

import sys
from pathlib import Path

import numpy as np
import pytest

from gyrogate.estimator.angles import angle_diff_deg, unwrap_deg
from gyrogate.estimator.api import EstimatorContext, run_method
from gyrogate.estimator.paper import PaperEstimator, PaperSettings

sys.path.insert(0, str(Path(__file__).parent))
from _estimator_drive import DECLINATION_DEG, make_drive

CTX = EstimatorContext(declination_deg=DECLINATION_DEG)
RATE_HZ = 50.0
K_Z = PaperSettings().loop_gain_z_per_s  # 1/s


def heading_error(h, d):
    return angle_diff_deg(h.heading_deg, d.heading_deg)


def test_raw_on_an_exact_drive_follows_truth_across_north():
    # No sensor errors: the integrated heading must track truth through turns, tilt and the
    # 0/360 wrap (the drive starts at 350 deg and swings +-57 deg around it).
    d = make_drive(duration_s=120.0, rate_hz=RATE_HZ)
    h = run_method("raw", d.imu, d.gps, CTX)
    assert np.abs(heading_error(h, d)).max() < 0.3
    assert np.all((h.heading_deg >= 0.0) & (h.heading_deg < 360.0))
    assert (h.heading_deg < 20.0).any() and (h.heading_deg > 340.0).any()
    assert np.abs(np.diff(unwrap_deg(h.heading_deg))).max() < 1.0  # no jumps at the wrap
    np.testing.assert_array_equal(h.bias_dps, 0.0)


def test_raw_drifts_with_the_bias_and_static_removes_it():
    bias = (0.05, -0.05, 0.4)
    d = make_drive(duration_s=120.0, rate_hz=RATE_HZ, gyro_bias_dps=bias, gyro_noise_dps=0.1)
    raw = heading_error(run_method("raw", d.imu, d.gps, CTX), d)
    # 0.4 deg/s for the 115 s after the rest: about 46 deg
    assert raw[-1] == pytest.approx(0.4 * 115.0, abs=6.0)
    n = 250  # the 5 s rest at 50 Hz
    st = run_method("static", d.imu, d.gps, CTX, static_samples=n)
    np.testing.assert_allclose(st.bias_dps[-1], d.imu.gyro_dps[:n].mean(axis=0), atol=1e-12)
    # what is left drifts at the calibration's own error (noise mean over 250 samples)
    residual_dps = bias[2] - st.bias_dps[-1, 2]
    assert heading_error(st, d)[-1] == pytest.approx(residual_dps * 115.0, abs=0.5)
    assert abs(residual_dps) < 0.03


def test_paper_learns_a_constant_z_bias_from_zero():
    # No static calibration: the loop alone must find 0.5 deg/s. Loop time constant
    # 1 / K_z = 33 s, differentiator delay W / 2 = 1 s: within 0.05 deg/s (10 %) on average
    # from 150 s on. The heading keeps the offset accumulated while learning, about
    # initial bias error / K_z = 0.5 / 0.03 = 17 deg: the paper's loop corrects the rate only.
    d = make_drive(
        duration_s=300.0,
        rate_hz=RATE_HZ,
        turn_rate_dps=2.0,
        speed_mps=8.0,
        gyro_bias_dps=(0.0, 0.0, 0.5),
        gyro_noise_dps=0.2,
        mag_noise_gauss=0.001,
    )
    h = run_method("paper", d.imu, d.gps, CTX, static_samples=0, xy_loops=False)
    late = (d.imu.t_s - d.imu.t_s[0]) >= 150.0
    assert np.mean(h.bias_dps[late, 2]) == pytest.approx(0.5, abs=0.05)
    err = heading_error(h, d)
    assert np.mean(err[late]) == pytest.approx(0.5 / K_Z, rel=0.15)
    assert np.std(err[late]) < 1.5  # the offset is steady: the drift is gone
    raw = heading_error(run_method("raw", d.imu, d.gps, CTX), d)
    assert abs(raw[-1]) > 100.0


def test_paper_tracks_a_bias_that_changes_after_the_static_calibration():
    # Static calibration sees 0.1 deg/s; the bias is 0.3 deg/s from t = 20 s on (a step).
    d = make_drive(
        duration_s=300.0,
        rate_hz=RATE_HZ,
        turn_rate_dps=2.0,
        speed_mps=8.0,
        gyro_bias_dps=(0.0, 0.0, 0.1),
        gyro_noise_dps=0.1,
        mag_noise_gauss=0.001,
    )
    tau = d.imu.t_s - d.imu.t_s[0]
    d.imu.gyro_dps[tau >= 20.0, 2] += 0.2
    paper = run_method("paper", d.imu, d.gps, CTX, static_samples=250)
    static = run_method("static", d.imu, d.gps, CTX, static_samples=250)
    late = tau >= 150.0
    assert np.mean(paper.bias_dps[late, 2]) == pytest.approx(0.3, abs=0.04)
    # static drifts 0.2 deg/s x 280 s = 56 deg; paper keeps about 0.2 / K_z = 6.7 deg
    assert abs(heading_error(static, d)[-1]) > 45.0
    assert np.mean(heading_error(paper, d)[late]) == pytest.approx(0.2 / K_Z, rel=0.2)
    assert np.abs(heading_error(paper, d)[late]).max() < 0.2 / K_Z + 2.0


def test_paper_holds_the_bias_through_magnetometer_loss():
    d = make_drive(
        duration_s=240.0,
        rate_hz=RATE_HZ,
        turn_rate_dps=2.0,
        speed_mps=8.0,
        gyro_bias_dps=(0.0, 0.0, 0.3),
        gyro_noise_dps=0.1,
        mag_noise_gauss=0.001,
        mag_loss=(100.0, 160.0),
    )
    est = PaperEstimator(CTX, static_samples=250)
    h = run_method(est, d.imu, d.gps)
    tau = d.imu.t_s - d.imu.t_s[0]
    lost = (tau >= 100.0) & (tau < 160.0)
    assert np.isfinite(h.heading_deg).all() and np.isfinite(h.bias_dps).all()
    assert np.ptp(h.bias_dps[lost, 2]) == 0.0  # held, not learned from nothing
    assert est.mag_lost_samples == int(lost.sum())
    err = heading_error(h, d)
    # The gyro carries the heading on the bias held at the loss. The paper's bias follows
    # K_z x (median-filtered compass error), so it is held with an error of up to ~0.1 deg/s
    # here: at most 6 deg in 60 s (raw would drift 0.3 x 60 = 18 deg).
    held = h.bias_dps[lost, 2][0]
    assert held == pytest.approx(0.3, abs=0.1)
    growth = err[lost] - err[np.argmax(lost) - 1]
    assert np.abs(growth).max() < 6.0
    assert growth[-1] == pytest.approx((0.3 - held) * 60.0, abs=1.0)
    # and the heading is still usable after the magnetometer returns
    assert np.abs(err[tau > 30.0]).max() < 8.0


def test_bad_rows_and_gaps_do_not_poison_the_state():
    d = make_drive(duration_s=60.0, rate_hz=RATE_HZ, gyro_bias_dps=(0, 0, 0.1))
    d.imu.gyro_dps[1000, 1] = np.nan
    d.imu.t_s[2000:] += 30.0  # a 30 s gap: the car turned in it, unseen
    tau = d.imu.t_s - d.imu.t_s[0]
    est = PaperEstimator(CTX, static_samples=250)
    h = run_method(est, d.imu, d.gps)
    assert est.bad_samples == 1 and est.gaps == 1
    assert h.heading_deg[1000] == h.heading_deg[999]
    # re-aligned to the compass right after the gap
    assert np.isfinite(h.heading_deg).all()
    assert abs(heading_error(h, d)[2000]) < 1.0
    assert tau[2000] > 69.0


def test_unknown_parameter_is_refused():
    with pytest.raises(TypeError, match="loop_gain"):
        PaperEstimator(CTX, loop_gain=1.0)
