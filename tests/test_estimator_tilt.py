import json
import math

import numpy as np
import pytest

from gyrogate.estimator.tilt import TiltEkf, TiltSettings, accel_tilt_deg, run_tilt_ekf


def gravity_body(roll_deg, pitch_deg):
    ph, th = math.radians(roll_deg), math.radians(pitch_deg)
    return np.array([math.sin(th), -math.sin(ph) * math.cos(th), -math.cos(ph) * math.cos(th)])


def test_accel_tilt_of_known_attitudes():
    roll, pitch = accel_tilt_deg([gravity_body(10.0, -5.0), [0.0, 0.0, -1.0]])
    np.testing.assert_allclose(roll, [10.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pitch, [-5.0, 0.0], atol=1e-12)


def test_converges_to_a_static_tilt_from_a_wrong_start():
    # Starts level (first sample says so), then the sensor sits at roll 10, pitch -5 with
    # 0.01 g of accelerometer noise per axis at 200 Hz and gyro noise 0.1 deg/s.
    rate_hz, n = 200.0, 6000
    rng = np.random.default_rng(7)
    t = np.arange(n) / rate_hz
    accel = np.tile(gravity_body(10.0, -5.0), (n, 1)) + rng.normal(0, 0.01, (n, 3))
    accel[0] = [0.0, 0.0, -1.0]
    gyro = rng.normal(0, 0.1, (n, 3))
    # A confident wrong start (0.5 deg sigma), so convergence runs at the filter's own pace.
    fast = TiltSettings(accel_noise_g_rthz=0.005, initial_sigma_deg=0.5)
    roll, pitch = run_tilt_ekf(t, gyro, accel, fast)
    # Time constant ~ accel density / gyro density ~ 2.9 s: after 20 s within 0.3 deg
    # (the noise floor: 0.01 g at 200 Hz is 0.0007 g/sqrt(Hz), about 0.15 deg over 3 s).
    after = t >= 20.0
    assert np.abs(roll[after] - 10.0).max() < 0.3
    assert np.abs(pitch[after] + 5.0).max() < 0.3
    assert abs(np.mean(roll[after]) - 10.0) < 0.05
    # and it did start from the wrong (level) attitude and take its time
    assert abs(roll[1]) < 1.0
    assert 1.0 < roll[int(rate_hz)] < 9.0


def test_follows_a_gyro_rotation_without_accelerometer_help():
    # Roll at 10 deg/s for 3 s; the accelerometer is gated out (reads 2 g), so only the
    # Euler-rate prediction moves the state.
    ekf = TiltEkf()
    ekf.initialise(0.0, 0.0, -1.0)
    for _ in range(300):
        ekf.predict(10.0, 0.0, 0.0, 0.01)
        assert not ekf.update(0.0, 0.0, -2.0, 0.01)
    assert ekf.roll_deg == pytest.approx(30.0, abs=1e-9)
    assert ekf.updates_skipped == 300


def test_yaw_rate_with_roll_moves_pitch_as_euler_kinematics_say():
    # Rolled 30 deg, a pure body z rate r gives theta' = -r sin(phi).
    ekf = TiltEkf()
    ekf.initialise(*gravity_body(30.0, 0.0))
    ekf.predict(0.0, 0.0, 10.0, 0.01)
    assert ekf.pitch_deg == pytest.approx(-10.0 * 0.5 * 0.01, rel=1e-9)


def test_state_round_trip_continues_identically():
    rng = np.random.default_rng(1)
    a = TiltEkf(TiltSettings(accel_noise_g_rthz=0.01))
    a.initialise(*gravity_body(3.0, 2.0))
    for _ in range(50):
        a.step(0.005, *rng.normal(0, 1, 3), *(gravity_body(3.0, 2.0) + rng.normal(0, 0.01, 3)))
    b = TiltEkf(TiltSettings(accel_noise_g_rthz=0.01))
    b.set_state(json.loads(json.dumps(a.get_state())))
    for _ in range(50):
        args = (0.005, *rng.normal(0, 1, 3), *gravity_body(3.0, 2.0))
        a.step(*args)
        b.step(*args)
    assert (a.roll_rad, a.pitch_rad) == (b.roll_rad, b.pitch_rad)
    assert a.sigma_deg == b.sigma_deg


def test_default_filter_converges_at_its_29_s_time_constant():
    rate_hz = 50.0
    n = int(200 * rate_hz)
    t = np.arange(n) / rate_hz
    accel = np.tile(gravity_body(-4.0, 6.0), (n, 1))
    accel[0] = [0.0, 0.0, -1.0]
    roll, pitch = run_tilt_ekf(t, np.zeros((n, 3)), accel, TiltSettings(initial_sigma_deg=0.5))
    tau_s = 0.05 / np.deg2rad(0.1)
    i_tau = int(tau_s * rate_hz)
    # about 1 - 1/e of the way after one time constant, converged after five
    assert 0.4 < pitch[i_tau] / 6.0 < 0.85
    assert abs(pitch[-1] - 6.0) < 0.1 and abs(roll[-1] + 4.0) < 0.1
