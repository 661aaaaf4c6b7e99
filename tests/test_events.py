"""The driving-event detector: units on made-up signals, and scored on simulated drives with
events put in (every one found) and on normal drives (nothing found)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gyrogate.estimator.events import (
    EventDetector,
    EventSettings,
    EventState,
    detect_series,
)

RATE_HZ = 240.0
G0 = 9.80665
TOLERANCE_S = 1.0  # a found event overlaps its truth widened by this


def _still(duration_s: float, pitch_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A car at rest (or on a slope, nose up by `pitch_deg`), FRD specific force in g."""
    t = np.arange(round(duration_s * RATE_HZ)) / RATE_HZ
    p = math.radians(pitch_deg)
    a = np.tile([math.sin(p), 0.0, -math.cos(p)], (len(t), 1))
    return t, a


def _pulse(t: np.ndarray, t0: float, length_s: float, peak: float) -> np.ndarray:
    u = (t - t0) / length_s
    return np.where((u >= 0) & (u <= 1), peak * np.sin(math.pi * np.clip(u, 0, 1)), 0.0)


def _braking_drive(decel_g: float = 0.5, pitch_deg: float = 0.0):
    """20 s: cruise at 15 m/s, brake at `decel_g` from 10 s to a stop, stand; GPS at 1 Hz."""
    t, a = _still(20.0, pitch_deg)
    v0 = 15.0
    stop_s = v0 / (decel_g * G0)
    braking = (t >= 10.0) & (t < 10.0 + stop_s)
    a[braking, 0] -= decel_g
    gps_t = np.arange(0.0, 20.0, 1.0)
    speed = np.clip(v0 - np.clip(gps_t - 10.0, 0, None) * decel_g * G0, 0, None)
    return t, a, gps_t, speed, stop_s


def test_settings_defaults_are_in_the_fleet_range():
    s = EventSettings()
    assert 0.3 <= s.braking_g <= 0.45 and 0.3 <= s.acceleration_g <= 0.45
    assert 0.3 <= s.cornering_g <= 0.45 and 0.2 <= s.min_duration_s <= 0.5
    assert s.impact_g == 2.5 and s.impact_min_s == 0.01 and s.saturation_g == 18.0


def test_harsh_braking_found_with_its_figures():
    t, a, gps_t, speed, stop_s = _braking_drive(0.5)
    lat = np.full(len(gps_t), 42.7)
    lon = np.full(len(gps_t), 23.3)
    heading = np.full(len(t), 123.0)
    events, _ = detect_series(t, a, gps_t, speed, lat, lon, heading)
    assert [e.kind for e in events] == ["braking"]
    e = events[0]
    assert e.start_s == pytest.approx(10.0, abs=0.2)
    assert e.end_s == pytest.approx(10.0 + stop_s, abs=0.2)
    assert e.peak_g == pytest.approx(0.5, abs=0.02)
    assert e.delta_v_mps == pytest.approx(-15.0, abs=1.0)
    assert e.speed_before_mps == pytest.approx(15.0) and e.speed_after_mps == 0.0
    assert e.gps_checked and e.heading_deg == 123.0
    assert (e.lat_deg, e.lon_deg) == (42.7, 23.3)


def test_a_slope_is_not_braking_and_braking_on_it_reads_true():
    # parked facing downhill on a 15 % slope: 0.15 g along x the whole time
    t, a = _still(60.0, pitch_deg=-math.degrees(math.atan(0.15)))
    assert detect_series(t, a)[0] == []
    t, a, gps_t, speed, _ = _braking_drive(0.4, pitch_deg=-8.0)
    events, _ = detect_series(t, a, gps_t, speed)
    assert [e.kind for e in events] == ["braking"]
    assert events[0].peak_g == pytest.approx(0.4, abs=0.03)


def test_below_threshold_or_too_short_is_no_event():
    t, a, gps_t, speed, _ = _braking_drive(0.25)
    assert detect_series(t, a, gps_t, speed)[0] == []
    t, a = _still(10.0)
    a[:, 0] -= _pulse(t, 5.0, 0.15, 0.8)  # a jolt: strong but 0.15 s
    a[:, 1] += _pulse(t, 7.0, 0.15, 0.8)
    assert detect_series(t, a)[0] == []


def test_braking_without_a_speed_drop_is_refused():
    t, a, gps_t, _, _ = _braking_drive(0.5)
    events, state = detect_series(t, a, gps_t, np.full(len(gps_t), 15.0))
    assert events == [] and state.rejected == 1
    # no GPS at all: kept, and it says it was not checked
    events, _ = detect_series(t, a)
    assert [e.kind for e in events] == ["braking"] and not events[0].gps_checked
    assert events[0].speed_before_mps is None


def test_acceleration_and_cornering():
    t, a = _still(30.0)
    a[(t >= 5.0) & (t < 8.0), 0] += 0.4
    a[(t >= 15.0) & (t < 17.0), 1] -= 0.5  # a left turn
    gps_t = np.arange(0.0, 30.0, 1.0)
    speed = 2.0 + np.clip(gps_t - 5.0, 0, 3.0) * 0.4 * G0
    events, _ = detect_series(t, a, gps_t, speed)
    assert [e.kind for e in events] == ["acceleration", "cornering"]
    assert events[0].delta_v_mps == pytest.approx(0.4 * G0 * 3.0, rel=0.1)
    assert events[1].peak_g == pytest.approx(0.5, abs=0.02) and events[1].delta_v_mps < 0


def test_impact_and_saturation():
    t, a = _still(10.0)
    a[:, 0] -= _pulse(t, 3.0, 0.06, 4.0)
    a[:, 0] -= _pulse(t, 6.0, 0.05, 22.0)
    a[:, 2] -= _pulse(t, 8.0, 0.03, 6.0)  # a vertical jolt (a pothole): no impact
    events, _ = detect_series(t, a)
    assert [e.kind for e in events] == ["impact", "impact"]
    first, second = events
    assert first.start_s == pytest.approx(3.0, abs=0.03) and first.peak_g == pytest.approx(4, 0.05)
    # half a sine: 2/pi x peak x length
    assert first.delta_v_mps == pytest.approx(2 / math.pi * 4.0 * G0 * 0.06, rel=0.15)
    assert not first.saturated and second.saturated


def test_block_size_and_a_saved_state_do_not_change_the_events():
    t, a, gps_t, speed, _ = _braking_drive(0.5)
    a[:, 1] += _pulse(t, 4.0, 0.05, 3.0)
    whole, _ = detect_series(t, a, gps_t, speed, block_s=30.0)
    small, _ = detect_series(t, a, gps_t, speed, block_s=0.1)
    assert [e.kind for e in whole] == [e.kind for e in small] == ["impact", "braking"]
    for x, y in zip(whole, small, strict=True):
        assert x.start_s == pytest.approx(y.start_s, abs=0.02)
        assert x.peak_g == pytest.approx(y.peak_g, abs=0.01)

    # stopped in the middle of the braking, saved as JSON, resumed: as if never stopped
    def two_blocks(save: bool) -> list[dict]:
        det = EventDetector()
        cut = int(11.0 * RATE_HZ)
        out = det.feed(t[:cut], a[:cut], gps_t[gps_t < 11.0], speed[gps_t < 11.0])
        if save:
            state = EventState.from_dict(json.loads(json.dumps(det.state.to_dict())))
            det = EventDetector(state=state)
        out += det.feed(t[cut:], a[cut:], gps_t[gps_t >= 11.0], speed[gps_t >= 11.0])
        out += det.flush()
        return [e.to_dict() for e in out]

    resumed = two_blocks(save=True)
    assert resumed == two_blocks(save=False)
    assert [e["kind"] for e in resumed] == ["impact", "braking"]


# --- scored on drives ---------------------------------------------------------------------


def _detect_drive(imu, gps):
    ok = np.asarray(gps.valid, dtype=bool)
    events, _ = detect_series(
        imu.t_s,
        imu.accel_g,
        gps.t_s[ok],
        gps.speed_mps[ok],
        gps.lat_deg[ok],
        gps.lon_deg[ok],
    )
    return events


def _matches(found, truth) -> bool:
    return (
        found.kind == truth.kind
        and found.start_s <= truth.end_s + TOLERANCE_S
        and found.end_s >= truth.start_s - TOLERANCE_S
    )


@pytest.fixture(scope="module")
def events5():
    from gyrogate.sim.drive import generate_drive
    from gyrogate.sim.world import World

    return generate_drive(World.from_scenario("events5"))


def test_every_event_put_into_events5_is_found(events5):
    settings = EventSettings()
    threshold = {
        "braking": settings.braking_g,
        "acceleration": settings.acceleration_g,
        "cornering": settings.cornering_g,
        "impact": settings.impact_g,
    }
    found = _detect_drive(events5.imu, events5.gps)
    harsh = [e for e in events5.events if e.peak_g > threshold[e.kind]]
    assert len(harsh) == 7  # the gentle pull away after the second stop is not harsh
    for truth in harsh:
        assert any(_matches(f, truth) for f in found), f"missed {truth}"
    # and nothing that was not put in
    for f in found:
        assert any(_matches(f, truth) for truth in harsh), f"false {f}"
    crash = [f for f in found if f.kind == "impact" and f.peak_g > 18.0]
    assert len(crash) == 1 and crash[0].saturated
    stops = [f for f in found if f.kind == "braking"]
    assert all(f.gps_checked and f.speed_after_mps < 1.0 < 10.0 < f.speed_before_mps for f in stops)


@pytest.mark.parametrize("name", ["paper10", "city30"])
def test_no_event_on_normal_drives(name):
    from gyrogate.sim.drive import generate_drive
    from gyrogate.sim.world import World

    drive = generate_drive(World.from_scenario(name))
    assert drive.events == []
    assert _detect_drive(drive.imu, drive.gps) == []


def test_no_event_on_the_real_town_drive():
    from gyrogate.bench.drives import default_data_dir
    from gyrogate.importers import read_vn100_gps, read_vn100_imu

    d = default_data_dir()
    if not (d / "town_imu.csv").exists():
        pytest.skip(f"{d}/town_imu.csv not there (set GYROGATE_VN100_DIR)")
    imu, _, _ = read_vn100_imu(d / "town_imu.csv")
    gps, _ = read_vn100_gps(d / "town_gps.csv")
    assert _detect_drive(imu, gps) == []


def test_a_gap_in_the_samples_ends_a_spell():
    t, a = _still(10.0)
    a[(t >= 4.8) & (t < 5.0), 0] -= 0.5
    keep = (t < 5.0) | (t >= 8.0)  # the link lost for 3 s in the middle of a braking
    a[(t >= 8.0) & (t < 8.2), 0] -= 0.5
    assert detect_series(t[keep], a[keep], block_s=0.5)[0] == []


def test_the_simulated_events_are_what_their_truth_says(events5):
    truth = events5.truth
    t, speed = truth["t"], truth["speed_mps"]
    stops = [e for e in events5.events if e.label == "hard_stop"]
    for e in stops:
        assert np.interp(e.start_s, t, speed) > 10.0 and np.interp(e.end_s + 0.1, t, speed) < 0.1
    swerve = next(e for e in events5.events if e.label == "swerve")
    heading = np.unwrap(np.radians(truth["heading_deg"]))
    before, after = np.interp([swerve.start_s - 0.1, swerve.end_s + 0.1], t, heading)
    assert abs(math.degrees(after - before)) < 1.0  # a lane change: back on the same heading
    kerb = next(e for e in events5.events if e.label == "kerb")
    near = (events5.imu.t_s >= kerb.start_s) & (events5.imu.t_s <= kerb.end_s)
    a = events5.imu.accel_g[near]
    assert a[:, 2].min() < -6.0 and a[:, 1].min() < -3.0  # up, and pushed left off a right kerb


def test_a_pulse_reaches_the_car_frame_through_any_mounting():
    import dataclasses

    from gyrogate.sim.drive import generate_drive
    from gyrogate.sim.scenario import DrivingEventSettings, load_scenario
    from gyrogate.sim.world import World

    sc = load_scenario("clean10")
    hit = DrivingEventSettings(kind="collision", t_s=20.0, peak_g=5.0, duration_s=0.08)
    imu = dataclasses.replace(sc.imu, mounting=["-y", "+x", "+z"])
    sc = dataclasses.replace(sc, duration_s=30.0, events=[hit], imu=imu)
    drive = generate_drive(World.from_scenario(sc))
    found, _ = detect_series(drive.imu.t_s, drive.imu.accel_g)
    assert [(f.kind, round(f.start_s)) for f in found] == [("impact", 20)]
    near = np.abs(drive.imu.t_s - 20.04) < 0.005
    assert drive.imu.accel_g[near, 0].min() < -4.5  # backwards in the car, whatever the mounting
