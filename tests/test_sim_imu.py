import math

import numpy as np
import pytest

from gyrogate.drivers.adis16405 import registers as reg
from gyrogate.settings import load_settings
from gyrogate.sim.drive import generate_drive
from gyrogate.sim.imu_model import quantize
from gyrogate.sim.scenario import Scenario
from gyrogate.sim.world import World

ND_DPS = 0.05  # datasheet: gyro noise density, deg/s/sqrt(Hz)
ND_MG = 0.5


def parked(seconds: float, **imu) -> World:
    """A car standing still for the whole scenario (engine idling unless told otherwise)."""
    table = {
        "duration_s": seconds,
        "standstill_s": seconds,
        "imu": {
            "temperature": {"start_c": 25.0, "end_c": 25.0},
            "gyro": {"bias_instability_dps": 0.0, "vibration_dps": 0.0},
            "accel": {"vibration_g": 0.0},
            **imu,
        },
    }
    return World(load_settings(Scenario, table))


@pytest.fixture(scope="module")
def still():
    return generate_drive(parked(120.0), rate_hz=240.0)


def test_white_noise_matches_the_density_at_240_hz(still):
    expected_dps = ND_DPS * math.sqrt(240.0 / 2)
    std = still.imu.gyro_dps.std(axis=0)
    assert std == pytest.approx([expected_dps] * 3, rel=0.1)
    expected_g = ND_MG * 1e-3 * math.sqrt(120.0)
    assert still.imu.accel_g.std(axis=0) == pytest.approx([expected_g] * 3, rel=0.1)


def test_noise_at_the_sensors_own_rate_is_the_datasheet_rms():
    # 819.2 SPS: the sensing element's 330 Hz band, 0.05 * sqrt(330) = 0.91 deg/s rms
    drive = generate_drive(parked(20.0), rate_hz=819.2)
    assert drive.imu.gyro_dps.std(axis=0) == pytest.approx([0.908] * 3, rel=0.1)


def test_outputs_are_quantized_to_the_lsb(still):
    for values, lsb in (
        (still.imu.gyro_dps, reg.GYRO_DPS_PER_LSB[300]),
        (still.imu.accel_g, reg.ACCEL_G_PER_LSB),
        (still.imu.mag_gauss, reg.MAG_GAUSS_PER_LSB),
    ):
        counts = values / lsb
        assert np.abs(counts - np.round(counts)).max() < 1e-6
        assert len(np.unique(values[:, 0])) > 5


def test_a_smaller_gyro_range_has_a_finer_lsb():
    drive = generate_drive(parked(5.0, gyro={"range_dps": 75}), rate_hz=240.0)
    counts = drive.imu.gyro_dps / 0.0125
    assert np.abs(counts - np.round(counts)).max() < 1e-6
    assert np.abs(drive.imu.gyro_dps / 0.05 - np.round(drive.imu.gyro_dps / 0.05)).max() > 0.2


def test_saturation_at_14_bits():
    out = quantize(np.array([1000.0, -1000.0, 409.5, np.nan]), 0.05)
    assert out[:3] == pytest.approx([8191 * 0.05, -8192 * 0.05, 409.5])
    assert np.isnan(out[3])
    assert quantize(np.array([30.0]), reg.ACCEL_G_PER_LSB)[0] == pytest.approx(8191 * 3.33e-3)


def test_initial_bias_is_seeded_and_scaled():
    w = parked(5.0, gyro={"bias_dps": 0.4, "bias_instability_dps": 0.0, "vibration_dps": 0.0})
    b = w.imu_model.gyro_bias0_dps
    assert np.all((np.abs(b) >= 0.2) & (np.abs(b) <= 0.4))
    drive = generate_drive(w, 240.0)
    assert drive.imu.gyro_dps.mean(axis=0) == pytest.approx(b, abs=0.02)


def test_temperature_drift_follows_the_cabin_warming():
    table = {
        "duration_s": 1200.0,
        "standstill_s": 1200.0,
        "imu": {
            "gyro": {
                "bias_instability_dps": 0.0,
                "noise_density_dps_rthz": 0.0,
                "vibration_dps": 0.0,
            },
        },
    }
    w = World(load_settings(Scenario, table))
    temp = w.sensors.column("temp_c", np.array([0.0, 600.0, 1200.0]))
    assert temp[0] == pytest.approx(15.0)
    assert temp[0] < temp[1] < temp[2]
    assert temp[2] == pytest.approx(25 - 10 * math.exp(-2), abs=0.01)  # tau 600 s
    gyro = w.sensors.at(np.array([0.0, 1200.0]), ["gyro_x", "gyro_y", "gyro_z"])
    coeff = w.imu_model.temp_coeff_dps_per_c
    assert np.all((np.abs(coeff) >= 0.008) & (np.abs(coeff) <= 0.012))
    drift = gyro[1] - gyro[0]
    assert np.sign(drift) == pytest.approx(np.sign(coeff))
    assert drift == pytest.approx(coeff * (temp[2] - temp[0]), rel=1e-6)


def test_engine_vibration_is_at_the_firing_frequency_and_grows_with_rpm():
    w = parked(20.0, accel={"vibration_g": 0.03, "noise_density_mg_rthz": 0.0})
    drive = generate_drive(w, rate_hz=819.2)
    az = drive.imu.accel_g[:, 2] - drive.imu.accel_g[:, 2].mean()
    spectrum = np.abs(np.fft.rfft(az))
    freqs = np.fft.rfftfreq(len(az), 1 / 819.2)
    assert freqs[np.argmax(spectrum)] == pytest.approx(2 * 800 / 60, abs=0.2)
    moving = World.from_scenario("paper10")
    t_fast = moving.trajectory.t_s[np.argmax(moving.trajectory.speed_mps)]
    scale = moving.sensors.column("vib_scale", np.array([1.0, t_fast]))
    assert scale[0] == pytest.approx(1.0) and scale[1] > 1.5
