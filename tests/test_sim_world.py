import math

import numpy as np
import pytest

from gyrogate.settings import load_settings
from gyrogate.sim.drive import generate_drive, summarize
from gyrogate.sim.scenario import Scenario
from gyrogate.sim.source import GpsSource, ImuSource
from gyrogate.sim.world import World


@pytest.fixture(scope="module")
def paper10():
    return World.from_scenario("paper10")


@pytest.fixture(scope="module")
def paper10_drive(paper10):
    return generate_drive(paper10, 240.0)


def test_static_compensation_drifts_like_the_paper_and_raw_is_worse(paper10_drive):
    s = summarize(paper10_drive)
    assert s.duration_s == pytest.approx(600.0)
    assert 10.0 <= s.static_drift_end_deg <= 35.0
    assert s.raw_drift_end_deg > 2 * s.static_drift_end_deg
    assert s.raw_drift_max_deg > 45.0
    # the first five minutes are much better than the end (the paper: usable for ~5 min)
    assert s.static_drift_max_deg == pytest.approx(s.static_drift_end_deg, rel=0.2)


def test_clean_drive_integrates_to_the_true_heading():
    s = summarize(generate_drive(World.from_scenario("clean10"), 240.0))
    assert s.raw_drift_max_deg < 0.5 and s.static_drift_max_deg < 0.5
    assert s.static_bias_dps == 0.0


def test_same_seed_same_drive_other_seed_other_drive(paper10, paper10_drive):
    again = generate_drive(World.from_scenario("paper10"), 240.0)
    assert np.array_equal(again.imu.gyro_dps, paper10_drive.imu.gyro_dps)
    assert np.array_equal(again.imu.mag_gauss, paper10_drive.imu.mag_gauss)
    assert np.array_equal(again.gps.lat_deg, paper10_drive.gps.lat_deg)
    assert np.array_equal(again.truth["heading_deg"], paper10_drive.truth["heading_deg"])
    other = generate_drive(World.from_scenario("paper10", seed=5), 240.0)
    assert not np.array_equal(other.imu.gyro_dps, paper10_drive.imu.gyro_dps)
    city_a = World.from_scenario("city30").trajectory
    city_b = World.from_scenario("city30", seed=31).trajectory
    assert city_a.distance_m[-1] != city_b.distance_m[-1]


def test_sources_implement_the_protocols(paper10):
    imu: ImuSource = paper10.imu_source()
    gps: GpsSource = paper10.gps_source()
    reading = imu.sample(0.0)
    assert len(reading.gyro_dps) == 3 and len(reading.accel_g) == 3
    assert reading.temp_c == pytest.approx(15.0)
    assert isinstance(gps.fix(0.0).lat_deg, float)
    with pytest.raises(ValueError, match="backwards"):
        imu.sample(-1.0)


def test_two_sources_of_one_world_give_the_same_stream(paper10):
    a, b = paper10.imu_source(), paper10.imu_source()
    times = np.arange(0, 2.0, 1 / 819.2)
    assert [a.sample(t) for t in times] == [b.sample(t) for t in times]


def test_streaming_equals_the_drive_where_deterministic():
    w = World.from_scenario("clean10")
    src = w.imu_source()
    times = np.sort(np.random.default_rng(1).uniform(0, 600, 2000))
    stream = np.array([[*r.gyro_dps, *r.accel_g, *r.mag_gauss] for r in map(src.sample, times)])
    batch = w.sensors.at(times)[:, :9]
    assert stream == pytest.approx(batch, abs=1e-12)
    # and the drive's (quantized) values are those, rounded to the LSB
    drive = generate_drive(w, 240.0)
    k = np.array([10, 5000, 70000, 140000])
    exact = w.sensors.at(drive.imu.t_s[k])[:, :3]
    assert drive.imu.gyro_dps[k] == pytest.approx(exact, abs=0.025 + 1e-9)


def test_streaming_noise_and_bias_match_the_drive_statistically():
    table = {"duration_s": 60.0, "standstill_s": 60.0}
    w = World(load_settings(Scenario, table))
    drive = generate_drive(w, 240.0)
    src = w.imu_source()
    stream = np.array([src.sample(t).gyro_dps for t in drive.imu.t_s])
    assert stream.std(axis=0) == pytest.approx(drive.imu.gyro_dps.std(axis=0), rel=0.05)
    # means: the same initial + temperature bias; the random walks differ by ~0.01 deg/s
    assert stream.mean(axis=0) == pytest.approx(drive.imu.gyro_dps.mean(axis=0), abs=0.03)
    assert stream.mean(axis=0) == pytest.approx(w.imu_model.gyro_bias0_dps, abs=0.03)
    # faster calls sample the sensing element's wider noise band
    fast = w.imu_source()
    hi = np.array([fast.sample(t).gyro_dps for t in np.arange(0, 30, 1 / 819.2)])
    assert hi.std(axis=0) == pytest.approx([0.05 * math.sqrt(330)] * 3, rel=0.1)


def test_random_walk_grows_like_the_in_run_stability():
    table = {
        "duration_s": 300.0,
        "standstill_s": 300.0,
        "imu": {"temperature": {"start_c": 25.0, "end_c": 25.0}},
    }
    finals = []
    for seed in range(12):
        w = World(load_settings(Scenario, table).with_seed(seed))
        src = w.imu_source()
        for t in np.arange(0.0, 300.01, 0.5):
            src.sample(t)
        finals.extend(src.random_walk_dps)
    assert np.std(finals) == pytest.approx(0.007, rel=0.35)


def test_mounting_rotates_sensor_axes_but_not_the_drive():
    base = {"duration_s": 30.0}
    rotated = {"duration_s": 30.0, "imu": {"mounting": ["-y", "+x", "+z"]}}
    wa = World(load_settings(Scenario, base).clean())
    wb = World(load_settings(Scenario, rotated).clean())
    t = 20.0
    a, b = wa.imu_source().sample(t), wb.imu_source().sample(t)
    # car forward = sensor -y, car right = sensor +x
    assert b.accel_g[1] == pytest.approx(-a.accel_g[0]) and b.accel_g[0] == pytest.approx(
        a.accel_g[1]
    )
    assert abs(a.accel_g[0]) > 0.01
    da, db = generate_drive(wa, 240.0), generate_drive(wb, 240.0)
    assert np.array_equal(da.imu.accel_g, db.imu.accel_g)


def test_streamed_vibration_and_biases_equal_the_vectorized_model():
    table = {
        "duration_s": 60.0,
        "imu": {
            "gyro": {"noise_density_dps_rthz": 0.0, "bias_instability_dps": 0.0},
            "accel": {"noise_density_mg_rthz": 0.0, "bias_instability_mg": 0.0},
        },
        "mag": {"noise_density_mgauss_rthz": 0.0},
    }
    w = World(load_settings(Scenario, table))
    times = np.arange(0.0, 60.0, 1 / 819.2)[::7]
    src = w.imu_source()
    stream = np.array([[*r.gyro_dps, *r.accel_g] for r in map(src.sample, times)])
    det = w.sensors.at(times)
    vib_g, vib_a = w.imu_model.vibration(det[:, 10], det[:, 11])
    batch = np.column_stack([det[:, 0:3] + vib_g, det[:, 3:6] + vib_a])
    assert stream == pytest.approx(batch, abs=1e-12)
    assert np.abs(vib_a).max() > 0.02  # the engine really shakes it
    at_rest = times < 4.9
    assert stream[at_rest, :3].mean(axis=0) == pytest.approx(w.imu_model.gyro_bias0_dps, abs=0.01)
