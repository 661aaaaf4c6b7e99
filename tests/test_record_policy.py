"""The record policy: which 1 Hz candidates are saved, and why."""

from __future__ import annotations

import math

import pytest

from gyrogate.daemon.record_policy import (
    REASONS,
    Candidate,
    PolicyState,
    RecordPolicy,
    RecordPolicySettings,
    RecordSelector,
    distance_m,
)
from gyrogate.settings import ConfigError, load_settings

LAT0, LON0 = 42.6977, 23.3219
M_PER_DEG_LAT = 111_195.0


def cand(t, heading=90.0, north_m=0.0, speed=10.0, gps_ok=True, mag_ok=True, events=()):
    lat = LAT0 + north_m / M_PER_DEG_LAT if gps_ok else math.nan
    lon = LON0 if gps_ok else math.nan
    return Candidate(t, heading, lat, lon, speed if gps_ok else math.nan, gps_ok, mag_ok, events)


def run(policy, cands):
    return [(c.t_s, d.reason, d.save_previous) for c in cands if (d := policy.offer(c)).save]


def test_defaults_have_units_and_load_from_toml():
    s = load_settings(RecordPolicySettings, {"min_angle_deg": 5, "max_period_s": 20})
    assert s.min_angle_deg == 5.0 and s.max_period_s == 20.0
    with pytest.raises(ConfigError, match="moving_hysteresis_mps"):
        load_settings(RecordPolicySettings, {"moving_speed_mps": 1.0, "moving_hysteresis_mps": 2})
    with pytest.raises(ConfigError, match="min_angle_deg"):
        load_settings(RecordPolicySettings, {"min_angle_deg": 0.0})


def test_first_then_period_on_a_straight_road():
    p = RecordPolicy(RecordPolicySettings(max_period_s=30.0, min_distance_m=1e6))
    saved = run(p, [cand(float(t), north_m=0.0) for t in range(0, 100)])
    assert saved == [
        (0.0, "first", False),
        (30.0, "period", False),
        (60.0, "period", False),
        (90.0, "period", False),
    ]


def test_distance_rule():
    p = RecordPolicy(RecordPolicySettings(min_distance_m=100.0, max_period_s=1000.0))
    saved = run(p, [cand(float(t), north_m=15.0 * t, speed=15.0) for t in range(0, 30)])
    # 15 m/s: 100 m after 6.67 s, so every 7 s.
    assert [t for t, _, _ in saved] == [0.0, 7.0, 14.0, 21.0, 28.0]
    assert {r for _, r, _ in saved[1:]} == {"distance"}


def test_angle_rule_marks_where_the_turn_began():
    s = RecordPolicySettings(min_angle_deg=10.0, max_period_s=1000.0, min_distance_m=1e6)
    p = RecordPolicy(s)
    headings = [90.0] * 20 + [120.0, 150.0, 180.0] + [180.0] * 10
    saved = run(p, [cand(float(t), heading=h) for t, h in enumerate(headings)])
    assert saved == [
        (0.0, "first", False),
        (20.0, "angle", True),  # and the candidate at 19 s, the turn's start
        (21.0, "angle", False),
        (22.0, "angle", False),
    ]
    no_mark = RecordPolicy(
        RecordPolicySettings(
            min_angle_deg=10.0, max_period_s=1000.0, mark_turn_start=False, min_distance_m=1e6
        )
    )
    assert run(no_mark, [cand(float(t), heading=h) for t, h in enumerate(headings)])[1] == (
        20.0,
        "angle",
        False,
    )


def test_angle_wraps_through_north():
    p = RecordPolicy(RecordPolicySettings(min_angle_deg=10.0, max_period_s=1000.0))
    saved = run(p, [cand(0.0, heading=355.0), cand(1.0, heading=3.0), cand(2.0, heading=6.0)])
    assert [t for t, _, _ in saved] == [0.0, 2.0]


def test_motion_start_and_stop_with_hysteresis_and_stop_period():
    s = RecordPolicySettings(
        moving_speed_mps=2.0,
        moving_hysteresis_mps=0.7,
        stop_period_s=100.0,
        max_period_s=1000.0,
        min_distance_m=1e6,
    )
    p = RecordPolicy(s)
    speeds = [0.0] * 5 + [1.9, 2.1, 1.5, 1.4, 1.2, 0.0] + [0.0] * 250
    saved = run(p, [cand(float(t), speed=v) for t, v in enumerate(speeds)])
    assert saved[:3] == [
        (0.0, "first", False),
        (6.0, "motion_start", False),
        (9.0, "motion_stop", False),
    ]
    assert [r for _, r, _ in saved[3:]] == ["stop_period", "stop_period"]
    assert [t for t, _, _ in saved[3:]] == [109.0, 209.0]


def test_no_speed_keeps_the_motion_state():
    p = RecordPolicy(RecordPolicySettings(max_period_s=1000.0, min_distance_m=1e6))
    p.offer(cand(0.0, speed=10.0))
    assert p.state.moving
    d = p.offer(Candidate(1.0, 90.0, math.nan, math.nan, math.nan, False, True))
    assert d.reason == "gps_lost" and p.state.moving


def test_flags_are_always_saved():
    p = RecordPolicy(RecordPolicySettings(max_period_s=1000.0, min_distance_m=1e6))
    cs = [
        cand(0.0),
        cand(1.0, gps_ok=False),
        cand(2.0, gps_ok=False),
        cand(3.0),
        cand(4.0, mag_ok=False),
        cand(5.0, mag_ok=False),
        cand(6.0),
    ]
    assert [r for _, r, _ in run(p, cs)] == [
        "first",
        "gps_lost",
        "gps_regained",
        "mag_bad",
        "mag_good",
    ]


def test_events_are_saved_and_bypass_the_minimum_period():
    p = RecordPolicy(RecordPolicySettings(min_period_s=10.0, max_period_s=1000.0))
    cs = [cand(0.0), cand(1.0, events=("harsh_brake",)), cand(2.0)]
    assert [(t, r) for t, r, _ in run(p, cs)] == [(0.0, "first"), (1.0, "event")]


def test_minimum_period_holds_a_change_of_state_but_does_not_lose_it():
    p = RecordPolicy(
        RecordPolicySettings(min_period_s=5.0, max_period_s=1000.0, min_distance_m=1e6)
    )
    cs = [cand(0.0), cand(1.0, gps_ok=False)] + [cand(float(t), gps_ok=False) for t in range(2, 8)]
    assert [(t, r) for t, r, _ in run(p, cs)] == [(0.0, "first"), (5.0, "gps_lost")]


def test_live_tracking_saves_every_candidate_until_its_end():
    p = RecordPolicy(RecordPolicySettings(max_period_s=1000.0, min_distance_m=1e6))
    p.offer(cand(0.0))
    p.go_live(until_s=5.0)
    saved = run(p, [cand(float(t)) for t in range(1, 10)])
    assert [(t, r) for t, r, _ in saved] == [(float(t), "live") for t in range(1, 5)]


def test_state_round_trips_and_a_restored_policy_decides_the_same():
    s = RecordPolicySettings(min_angle_deg=10.0, max_period_s=20.0)
    cs = [cand(float(t), heading=90.0 + 3 * t, north_m=10.0 * t) for t in range(40)]
    whole = RecordPolicy(s)
    expected = [whole.offer(c) for c in cs]
    first = RecordPolicy(s)
    got = [first.offer(c) for c in cs[:17]]
    restored = RecordPolicy(s, PolicyState.from_dict(first.state.to_dict()))
    got += [restored.offer(c) for c in cs[17:]]
    assert got == expected
    assert PolicyState.from_dict(PolicyState().to_dict()) == PolicyState()
    import json

    json.dumps(first.state.to_dict(), allow_nan=False)


@pytest.mark.parametrize(
    "bad", [{"saved_t_s": "x"}, {"moving": 1}, {"held_reason": "nope"}, {"moving": None}]
)
def test_state_from_dict_refuses_bad_values(bad):
    with pytest.raises(ValueError):
        PolicyState.from_dict(bad)


def test_every_reason_given_is_listed():
    p = RecordPolicy(RecordPolicySettings(min_angle_deg=5.0, max_period_s=3.0, stop_period_s=4.0))
    cs = [
        cand(
            float(t),
            heading=(37.0 * t) % 360,
            speed=(t % 7) * 1.0,
            gps_ok=t % 5 != 0,
            mag_ok=t % 3 != 0,
            events=("x",) if t % 11 == 0 else (),
        )
        for t in range(60)
    ]
    assert {d.reason for c in cs if (d := p.offer(c)).save} <= set(REASONS)


def test_distance_m():
    assert distance_m(LAT0, LON0, LAT0 + 1000.0 / M_PER_DEG_LAT, LON0) == pytest.approx(1000, 0.01)


def test_a_candidate_without_heading_is_judged_on_the_other_rules():
    p = RecordPolicy(RecordPolicySettings(max_period_s=10.0, min_distance_m=1e6))
    cs = [cand(0.0)] + [cand(float(t), heading=math.nan) for t in range(1, 12)]
    assert [(t, r) for t, r, _ in run(p, cs)] == [(0.0, "first"), (10.0, "period")]
    assert p.state.saved_heading_deg == 90.0  # a record without heading does not reset it


def test_candidate_from_a_heading_record():
    from gyrogate.records import HeadingRecord

    r = HeadingRecord(
        "car-001",
        100.0,
        LAT0,
        LON0,
        12.0,
        80.0,
        81.0,
        0.2,
        0.0,
        0.0,
        (0.0, 0.0, 0.0),
        False,
        True,
        "fused",
        seq=7,
    )
    c = Candidate.from_record(r, ("harsh_brake",))
    assert (c.t_s, c.heading_deg, c.speed_mps, c.gps_ok, c.mag_ok, c.events) == (
        100.0,
        81.0,
        12.0,
        True,
        False,
        ("harsh_brake",),
    )


def _rec(t, heading=90.0, north_m=0.0, speed=10.0):
    import dataclasses

    from gyrogate.bench.uplink_rig import make_record

    lat = LAT0 + north_m / M_PER_DEG_LAT
    base = make_record(1, t_unix_s=t)
    return dataclasses.replace(
        base, lat_deg=lat, lon_deg=LON0, speed_mps=speed, heading_deg=heading, gps_ok=True
    )


def test_selector_keeps_the_turn_start_across_calls_and_counts_reasons():
    sel = RecordSelector(RecordPolicySettings())
    straight = [_rec(t, north_m=10.0 * t) for t in range(1000, 1010)]
    kept = sel.select(straight[:5]) + sel.select(straight[5:])
    assert [r.t_unix_s for r in kept] == [1000]
    # The turn starts in the next call: the candidate before it (t=1009) comes back too.
    kept = sel.select([_rec(1010, heading=100.0, north_m=100.0)])
    assert [r.t_unix_s for r in kept] == [1009, 1010]
    st = sel.status()
    assert st["candidates"] == 11 and st["saved"] == 3
    assert st["reasons"] == {"first": 1, "turn_start": 1, "angle": 1}


def test_every_second_keeps_every_candidate():
    sel = RecordSelector(load_settings(RecordPolicySettings, {"policy": "every_second"}))
    recs = [_rec(t, north_m=10.0 * t) for t in range(1000, 1100)]
    assert sel.select(recs) == recs
    assert sel.status()["saved"] == sel.status()["candidates"] == 100


def test_records_section_refuses_nan_negatives_and_unknown_policies():
    from gyrogate.app.config import GatewaySettings

    bad = {
        "records": {
            "min_angle_deg": math.nan,
            "min_distance_m": -1.0,
            "max_period_s": -5,
            "min_period_s": -0.5,
            "policy": "sometimes",
        }
    }
    with pytest.raises(ConfigError) as err:
        load_settings(GatewaySettings, bad)
    text = str(err.value)
    assert "records.min_angle_deg: NaN is not allowed" in text
    assert "records.min_distance_m: -1.0 m is below the minimum" in text
    assert "records.max_period_s: -5.0 s is below the minimum" in text
    assert "records.min_period_s: -0.5 s is below the minimum" in text
    assert "records.policy: 'sometimes' is not one of tracker, every_second" in text
