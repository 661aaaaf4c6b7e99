import math

import numpy as np
import pytest

from gyrogate.sim.motion import G0_MPS2, body_rates, euler_to_dcm, integrate_body_rates
from gyrogate.sim.world import World


@pytest.fixture(scope="module")
def world():
    return World.from_scenario("clean10")


def test_integrated_body_rates_reproduce_the_attitude_after_ten_minutes(world):
    tr = world.trajectory
    yaw, pitch, roll = integrate_body_rates(
        tr.t_s, tr.rate_body_rps, tr.heading_rad[0], tr.pitch_rad[0], tr.roll_rad[0]
    )
    assert tr.duration_s == pytest.approx(600.0)
    assert abs(math.degrees(yaw[-1] - tr.heading_rad[-1])) < 0.1
    assert np.degrees(np.abs(yaw - tr.heading_rad)).max() < 0.1
    assert np.degrees(np.abs(pitch - tr.pitch_rad)).max() < 0.05
    assert np.degrees(np.abs(roll - tr.roll_rad)).max() < 0.05


def test_the_same_holds_for_the_gyro_output_at_240_hz(world):
    t = np.arange(0, 600 * 240 + 1) / 240.0
    gyro_dps = world.sensors.at(t, ["gyro_x", "gyro_y", "gyro_z"])
    heading = world.truth.column("heading_rad", t)
    yaw, _, _ = integrate_body_rates(t, np.radians(gyro_dps), heading[0], 0.0, 0.0)
    assert abs(math.degrees(yaw[-1] - heading[-1])) < 0.1


def test_a_wrong_rate_transform_would_be_caught(world):
    # Pure yaw rate into r alone (ignoring pitch and roll) must not pass the 0.1 deg check
    # over a drive with grade and body roll: guards the consistency test itself.
    tr = world.trajectory
    naive = tr.rate_body_rps.copy()
    yaw_rate = np.gradient(tr.heading_rad, 0.01)
    naive[:, 2] = yaw_rate + 0.002 * np.sign(yaw_rate)
    yaw, _, _ = integrate_body_rates(tr.t_s, naive, tr.heading_rad[0], 0.0, 0.0)
    assert abs(math.degrees(yaw[-1] - tr.heading_rad[-1])) > 0.1


def test_euler_rate_transform_of_a_pure_roll_and_a_level_yaw():
    z = np.zeros(1)
    assert body_rates(z, z, z, z, np.ones(1))[0] == pytest.approx([1, 0, 0])
    assert body_rates(z, z, np.ones(1), z, z)[0] == pytest.approx([0, 0, 1])
    # pitched up 90 deg... almost: yaw rate appears on -x
    p = np.array([math.radians(89.0)])
    assert body_rates(p, z, np.ones(1), z, z)[0][0] == pytest.approx(-math.sin(p[0]))
    r = euler_to_dcm(np.array([math.pi / 2]), z, z)[0]
    assert r @ np.array([1.0, 0, 0]) == pytest.approx([0, 1, 0], abs=1e-12)  # nose east


def test_accelerometer_reads_minus_one_g_at_rest(world):
    t = np.arange(0, 4.9, 0.01)
    assert world.truth.column("speed_mps", t).max() == 0.0
    accel = world.sensors.at(t, ["accel_x", "accel_y", "accel_z"])
    assert accel == pytest.approx(np.tile([0.0, 0.0, -1.0], (len(t), 1)), abs=1e-9)


def test_specific_force_has_the_turns_centripetal_part(world):
    tr = world.trajectory
    v = tr.speed_mps
    yaw_rate = np.gradient(tr.heading_rad, 0.01)
    turning = np.abs(yaw_rate) > 0.1
    assert turning.sum() > 1000
    course_rate = np.gradient(tr.course_rad, 0.01)
    slip = tr.course_rad - tr.heading_rad
    a_y = v * course_rate * np.cos(slip) + np.gradient(v, 0.01) * np.sin(slip)
    expected_y = a_y / G0_MPS2 - np.sin(tr.roll_rad) * np.cos(tr.pitch_rad)
    # the road's grade tilts the velocity a little out of the horizontal plane; small
    assert tr.specific_force_g[turning, 1] == pytest.approx(expected_y[turning], abs=0.01)
    # right turns push to the right (+y) and roll the body to the left (outwards)
    right = yaw_rate > 0.2
    assert (tr.specific_force_g[right, 1] > 0).mean() > 0.95


def test_standstill_then_smooth_driving_with_stops(world):
    tr = world.trajectory
    v = tr.speed_mps
    moving = np.flatnonzero(v > 0)
    assert 5.0 <= tr.t_s[moving[0]] < 5.2
    a = np.gradient(v, 0.01)
    jerk = np.gradient(a, 0.01)
    sc = world.scenario.driver
    assert a.max() <= sc.accel_mps2 * 1.1 and a.min() >= -sc.brake_mps2 * 1.3
    assert np.percentile(np.abs(jerk), 99.9) < 3 * sc.jerk_mps3
    starts = np.flatnonzero((v[1:] > 0) & (v[:-1] == 0))
    assert len(starts) >= 4  # the start and a light on each lap
    assert v.max() < 60 / 3.6 + 0.1


def test_three_laps_of_right_hand_corners_and_a_closed_course(world):
    tr = world.trajectory
    assert math.degrees(tr.heading_rad[-1] - tr.heading_rad[0]) == pytest.approx(1080, abs=1)
    lap = tr.route.lap_m
    for k in (1, 2):
        i = np.argmax(tr.distance_m >= k * lap)
        assert math.hypot(tr.north_m[i], tr.east_m[i]) < 30.0
    assert tr.turns == 15
    assert np.abs(tr.lat_deg - 42.6977).max() < 0.02
    assert np.abs(tr.lon_deg - 23.3219).max() < 0.02


def test_grade_camber_and_body_motion_give_pitch_and_roll(world):
    tr = world.trajectory
    pitch = np.degrees(tr.pitch_rad)
    roll = np.degrees(tr.roll_rad)
    assert 0.5 < np.abs(pitch).max() < 5.0
    assert 0.3 < np.abs(roll).max() < 5.0
    assert tr.alt_m.max() - tr.alt_m.min() > 2.0


def _route_of(segments):
    from gyrogate.settings import load_settings
    from gyrogate.sim.motion import build_route
    from gyrogate.sim.scenario import Scenario

    sc = load_settings(Scenario, {"route": {"segments": segments}})
    return build_route(sc, np.random.default_rng(0))


@pytest.mark.parametrize(("exit_no", "heading_change_deg"), [(1, 90), (2, 0), (3, -90), (4, -180)])
def test_roundabout_exits(exit_no, heading_change_deg):
    route = _route_of([{"kind": "roundabout", "exit": exit_no, "radius_m": 15.0}])
    total = math.degrees(route.curvature_per_m.sum() * (route.s_m[1] - route.s_m[0]))
    assert total == pytest.approx(heading_change_deg, abs=1e-6)
    assert route.curvature_per_m.min() == pytest.approx(-1 / 15.0, rel=0.05)  # anticlockwise


def test_lane_change_shifts_sideways_without_turning():
    route = _route_of([{"kind": "lane_change", "side": "left", "length_m": 50.0}])
    ds = route.s_m[1] - route.s_m[0]
    heading = np.cumsum(route.curvature_per_m) * ds
    lateral = np.cumsum(np.sin(heading)) * ds
    assert abs(heading[-1]) < 1e-6
    assert lateral[-1] == pytest.approx(-3.5, abs=0.1)  # left is negative (FRD y is right)


def test_turn_speed_is_limited_by_lateral_acceleration():
    route = _route_of([{"kind": "turn", "angle_deg": 90.0, "radius_m": 20.0, "speed_kmh": 50}])
    assert route.limit_mps.min() == pytest.approx(math.sqrt(2.5 * 20.0), rel=0.01)
