import math

import numpy as np
import pytest

from gyrogate.sim.world import World


def _wrap(deg):
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def paper10():
    return World.from_scenario("paper10")


@pytest.fixture(scope="module")
def clean():
    return World.from_scenario("clean10")


def _series(world):
    gps = world.gps_source()
    return gps.series(gps.fix_times(world.duration_s))


def test_cog_follows_true_heading_when_driving_straight(paper10):
    fixes = _series(paper10)
    t_sol = fixes.t_s - paper10.scenario.gps.latency_s
    heading = np.degrees(paper10.truth.column("heading_rad", t_sol))
    yaw_rate = np.degrees(
        paper10.truth.column("heading_rad", t_sol + 0.5)
        - paper10.truth.column("heading_rad", t_sol - 0.5)
    )
    straight = (fixes.speed_mps > 8.0) & (np.abs(yaw_rate) < 0.05)
    assert straight.sum() > 100
    err = _wrap(fixes.cog_deg[straight] - heading[straight])
    # velocity noise 0.08 m/s per axis at > 8 m/s: well under a degree rms
    assert np.sqrt(np.mean(err**2)) < 1.0
    assert np.abs(err).max() < 4.0


def test_cog_is_meaningless_at_a_standstill(paper10):
    fixes = _series(paper10)
    still = fixes.t_s < 5.0
    assert fixes.speed_mps[still].max() < 0.5
    assert np.std(fixes.cog_deg[fixes.t_s < 5.5]) > 20.0


def test_clean_cog_is_the_true_course_with_latency_and_side_slip(clean):
    fixes = _series(clean)
    latency = clean.scenario.gps.latency_s
    moving = fixes.speed_mps > 1.0
    course = np.degrees(clean.truth.column("course_rad", fixes.t_s - latency))
    assert _wrap(fixes.cog_deg[moving] - course[moving]) == pytest.approx(0.0, abs=1e-6)
    heading = np.degrees(clean.truth.column("heading_rad", fixes.t_s - latency))
    slip = _wrap(fixes.cog_deg[moving] - heading[moving])
    # a point ahead of the rear axle moves towards the inside of the curve
    turn = np.degrees(
        clean.truth.column("heading_rad", fixes.t_s - latency + 0.1)
        - clean.truth.column("heading_rad", fixes.t_s - latency - 0.1)
    )[moving]
    slipping = np.abs(slip) > 0.5
    assert slipping.sum() > 20 and np.abs(slip).max() > 2.0
    assert np.all(np.sign(slip[slipping]) == np.sign(turn[slipping]))
    # speed over ground: the horizontal part of the speed along the graded road
    vel = clean.truth.at(fixes.t_s - latency, ["v_north_mps", "v_east_mps"])
    assert fixes.speed_mps == pytest.approx(np.hypot(vel[:, 0], vel[:, 1]), abs=1e-9)
    speed = clean.truth.column("speed_mps", fixes.t_s - latency)
    assert fixes.speed_mps == pytest.approx(speed, abs=0.01)


def test_position_noise_is_metres(paper10):
    fixes = _series(paper10)
    lat = paper10.truth.column("lat_deg", fixes.t_s - 0.2)
    lon = paper10.truth.column("lon_deg", fixes.t_s - 0.2)
    north = (fixes.lat_deg - lat) * 111_000
    east = (fixes.lon_deg - lon) * 111_000 * math.cos(math.radians(42.7))
    rms = math.sqrt(np.mean(north**2 + east**2))
    assert 0.5 < rms < 8.0


def test_tunnel_outage_gives_invalid_fixes():
    w = World.from_scenario("long60")
    fixes = _series(w)
    assert w.scenario.gps.rate_hz == 5.0
    assert np.diff(fixes.t_s) == pytest.approx(0.2)
    outage = (fixes.t_s >= 2700.0) & (fixes.t_s < 2820.0)
    assert outage.sum() == 600
    assert not fixes.valid[outage].any()
    assert fixes.valid[~outage].all()
    assert np.isnan(fixes.lat_deg[outage]).all() and np.isnan(fixes.cog_deg[outage]).all()
    fix = w.gps_source().fix(2750.0)
    assert not fix.valid and fix.num_sats == 0
    assert fix.t_unix_s == pytest.approx(w.scenario.gps.t0_unix_s + 2750.0)


def test_streaming_fixes_equal_the_drive_writers(paper10):
    from gyrogate.sim.drive import generate_drive

    drive = generate_drive(paper10, 240.0)
    src = paper10.gps_source()
    for i in range(5):
        f = src.fix(float(drive.gps.t_s[i]))
        assert f.lat_deg == drive.gps.lat_deg[i] and f.course_deg == drive.gps.cog_deg[i]
    again = _series(paper10)
    assert np.array_equal(again.lat_deg, drive.gps.lat_deg)
    assert np.array_equal(again.cog_deg, drive.gps.cog_deg)


def test_seeded_short_no_fix_periods_in_the_city():
    w = World.from_scenario("city30")
    assert w.scenario.gps.no_fix_per_hour > 0
    short = [o for o in w.gps_no_fix if o.duration_s <= 10.0]
    assert short
    fixes = _series(w)
    invalid = ~fixes.valid
    assert invalid.any()
    o = short[0]
    inside = (fixes.t_s >= o.t_s) & (fixes.t_s < o.t_s + o.duration_s)
    assert invalid[inside].all()
    assert World.from_scenario("city30").gps_no_fix == w.gps_no_fix


def test_town_receiver_errors_in_the_city_and_not_on_the_paper_course(paper10):
    w = World.from_scenario("city30")
    g = w.scenario.gps
    assert g.multipath_per_hour > 0 and g.stale_per_hour > 0
    assert g.latency_jitter_s > 0 and g.low_speed_course_bias_deg > 0

    def course_errors(world):
        fixes = _series(world)
        t_sol = fixes.t_s - world.scenario.gps.latency_s
        heading = np.degrees(world.truth.column("heading_rad", t_sol))
        fast = fixes.valid & (fixes.speed_mps > 8.0)
        err = np.abs(_wrap(fixes.cog_deg - heading))[fast]
        same = (np.diff(fixes.lat_deg) == 0) & (np.diff(fixes.cog_deg) == 0)
        return err, int((same & fixes.valid[1:] & (fixes.speed_mps[1:] > 1.0)).sum())

    err, repeated = course_errors(w)
    # Multipath: the course off by > 10 deg at speed on several epochs; stale fixes repeated.
    assert (err > 10.0).sum() >= 3
    assert repeated >= 2
    err0, repeated0 = course_errors(paper10)
    assert (err0 > 10.0).sum() == 0 and repeated0 == 0
