"""The record policy's opening window (max_deviation_deg, max_offset_m): the candidate before
is saved where the line from the last saved record stops fitting."""

from __future__ import annotations

import itertools
import json
import math
import random

import pytest

from gyrogate.daemon.record_policy import (
    REASONS,
    WINDOW_CANDIDATES,
    Candidate,
    PolicyState,
    RecordPolicy,
    RecordPolicySettings,
    RecordSelector,
    signed_turn_deg,
)
from gyrogate.settings import ConfigError, load_settings

LAT0, LON0 = 42.6977, 23.3219
M_PER_DEG_LAT = 111_195.0
M_PER_DEG_LON = M_PER_DEG_LAT * math.cos(math.radians(LAT0))

# No distance or period save in the way, unless a test says so.
WINDOW = {"max_deviation_deg": 4.0, "max_period_s": 1000.0, "min_distance_m": 1e6}


def cand(t, heading=90.0, east_m=0.0, north_m=0.0, speed=10.0, gps_ok=True, events=()):
    lat = LAT0 + north_m / M_PER_DEG_LAT if gps_ok else math.nan
    lon = LON0 + east_m / M_PER_DEG_LON if gps_ok else math.nan
    return Candidate(t, heading, lat, lon, speed if gps_ok else math.nan, gps_ok, True, events)


def saved_times(policy, cands):
    """The times saved, in order, with why: (t, reason) for each, the one before included."""
    out, previous = [], None
    for c in cands:
        d = policy.offer(c)
        if d.save_previous and previous is not None:
            out.append((previous.t_s, d.previous_reason))
        if d.save:
            out.append((c.t_s, d.reason))
        previous = None if d.save else c
    return out


def turn(headings_before, rate_dps, turn_s, headings_after, start=90.0):
    """A straight at `start`, a steady turn of rate_dps for turn_s seconds, a straight."""
    hs = [start] * headings_before
    hs += [start + rate_dps * (k + 1) for k in range(turn_s)]
    hs += [hs[-1]] * headings_after
    return [h % 360.0 for h in hs]


def test_settings_load_with_units_and_bounds():
    s = load_settings(RecordPolicySettings, {"max_deviation_deg": 4, "max_offset_m": 5})
    assert (s.max_deviation_deg, s.max_offset_m) == (4.0, 5.0)
    assert RecordPolicySettings().max_deviation_deg == 0.0  # off: the angle rule
    with pytest.raises(ConfigError, match="max_deviation_deg"):
        load_settings(RecordPolicySettings, {"max_deviation_deg": -1})
    with pytest.raises(ConfigError, match="max_offset_m"):
        load_settings(RecordPolicySettings, {"max_offset_m": -1})


def test_a_steady_turn_costs_its_start_and_its_end():
    hs = turn(20, 10.0, 9, 20)  # 90 -> 180 deg at 10 deg/s, 20..28 s
    saved = saved_times(
        RecordPolicy(RecordPolicySettings(**WINDOW)), [cand(float(t), h) for t, h in enumerate(hs)]
    )
    # 19 s: the last candidate on the first straight; 28 s: the first on the second.
    assert saved == [(0.0, "first"), (19.0, "deviation"), (28.0, "deviation")]
    # The angle rule saves every 6 degrees of the same turn.
    angle = RecordPolicy(RecordPolicySettings(max_period_s=1000.0, min_distance_m=1e6))
    assert len(saved_times(angle, [cand(float(t), h) for t, h in enumerate(hs)])) > 8


def test_a_turn_through_north_is_interpolated_the_shorter_way():
    hs = turn(10, 10.0, 6, 10, start=340.0)  # 340 -> 40 deg
    saved = saved_times(
        RecordPolicy(RecordPolicySettings(**WINDOW)), [cand(float(t), h) for t, h in enumerate(hs)]
    )
    assert saved == [(0.0, "first"), (9.0, "deviation"), (15.0, "deviation")]


def test_a_turn_that_speeds_up_gets_the_records_its_bend_needs():
    # 2, 4, 8, 16, 32 deg a second: no straight line fits it within 4 deg.
    hs = [90.0] * 10 + [90.0 + 2.0 * (2**k - 1) for k in range(1, 6)] + [152.0] * 10
    p = RecordPolicy(RecordPolicySettings(**WINDOW))
    saved = saved_times(p, [cand(float(t), h) for t, h in enumerate(hs)])
    assert len(saved) >= 5
    assert {r for _, r in saved[1:]} == {"deviation"}


def test_the_position_is_kept_within_max_offset_m_of_the_line():
    # The same heading all along, but the car moves 12 m sideways between 20 and 24 s: only
    # the position can show it.
    cs = [
        cand(float(t), 90.0, east_m=10.0 * t, north_m=3.0 * max(0, min(t - 20, 4)))
        for t in range(60)
    ]
    heading_only = RecordPolicy(RecordPolicySettings(**WINDOW))
    assert saved_times(heading_only, cs) == [(0.0, "first")]
    with_offset = RecordPolicy(RecordPolicySettings(**WINDOW, max_offset_m=5.0))
    # 21 s: the line from 0 s to the 22 s fix misses the 20 s one by 5.5 m; 27 s: the line
    # from 21 s to the 28 s fix misses the 24 s one by 5.1 m.
    assert saved_times(with_offset, cs) == [
        (0.0, "first"),
        (21.0, "deviation"),
        (27.0, "deviation"),
    ]


def test_a_straight_still_saves_by_period_and_distance():
    s = RecordPolicySettings(max_deviation_deg=4.0, max_period_s=60.0, min_distance_m=1000.0)
    slow = [cand(float(t), 90.0, east_m=5.0 * t, speed=5.0) for t in range(130)]
    assert saved_times(RecordPolicy(s), slow) == [
        (0.0, "first"),
        (60.0, "period"),
        (120.0, "period"),
    ]
    fast = [cand(float(t), 90.0, east_m=25.0 * t, speed=25.0) for t in range(90)]
    assert saved_times(RecordPolicy(s), fast) == [
        (0.0, "first"),
        (40.0, "distance"),
        (80.0, "distance"),
    ]


def rebuild(saved, t):
    """The heading the fleet draws at t: linear in time between saved records, the shorter
    way round (bench.onair.rebuild_scores)."""
    for (t0, h0), (t1, h1) in itertools.pairwise(saved):
        if t0 <= t <= t1:
            return h0 + signed_turn_deg(h0, h1) * (t - t0) / (t1 - t0)
    raise AssertionError(f"{t} is outside the saved records")


@pytest.mark.parametrize("seed", range(20))
def test_every_candidate_is_rebuilt_within_the_tolerance(seed):
    """The window's promise: between two saved records, the line drawn through them misses
    no candidate by more than max_deviation_deg (here on random wandering headings)."""
    rng = random.Random(seed)
    h, hs = rng.uniform(0, 360), []
    for _ in range(300):
        h = (h + rng.choice([0.0, 0.0, 0.3, -0.3, rng.uniform(-25, 25)])) % 360.0
        hs.append(h)
    cs = [cand(float(t), hh) for t, hh in enumerate(hs)]
    p = RecordPolicy(RecordPolicySettings(**WINDOW))
    saved_t = [t for t, _ in saved_times(p, cs)] + [cs[-1].t_s]
    saved = [(t, hs[int(t)]) for t in sorted(set(saved_t))]
    worst = max(abs(signed_turn_deg(rebuild(saved, c.t_s), c.heading_deg)) for c in cs)
    assert worst <= 4.0 + 1e-9
    assert len(saved) < len(cs) / 2


def test_the_angle_rule_is_off_while_the_window_is_on():
    hs = turn(10, 10.0, 9, 10)
    p = RecordPolicy(RecordPolicySettings(**WINDOW, min_angle_deg=1.0))
    assert "angle" not in {
        r for _, r in saved_times(p, [cand(float(t), h) for t, h in enumerate(hs)])
    }


def test_the_window_is_bounded():
    p = RecordPolicy(RecordPolicySettings(**{**WINDOW, "max_period_s": 1e5}))
    n = WINDOW_CANDIDATES + 10
    longest, saved = 0, []
    for t in range(n):
        d = p.offer(cand(float(t), 90.0))
        longest = max(longest, len(p.state.window))
        if d.save_previous:
            saved.append((t - 1, d.previous_reason))
    assert longest == WINDOW_CANDIDATES
    assert saved == [(WINDOW_CANDIDATES, "window_full")]
    assert "window_full" in REASONS and "deviation" in REASONS


def test_a_stop_or_a_saved_record_empties_the_window():
    p = RecordPolicy(RecordPolicySettings(**WINDOW))
    for t in range(5):
        p.offer(cand(float(t), 90.0))
    assert len(p.state.window) == 4
    p.offer(cand(5.0, 90.0, speed=0.0))  # motion_stop
    assert p.state.window == []
    p.offer(cand(6.0, 90.0, speed=0.0))
    assert p.state.window == []  # stopped: nothing kept


def test_an_event_inside_a_bend_saves_it_and_the_candidate_before():
    hs = turn(10, 10.0, 9, 10)
    cs = [cand(float(t), h, events=("harsh_brake",) if t == 12 else ()) for t, h in enumerate(hs)]
    saved = saved_times(RecordPolicy(RecordPolicySettings(**WINDOW)), cs)
    assert (12.0, "event") in saved and (9.0, "deviation") in saved


def test_state_mid_window_round_trips_through_json_and_decides_the_same():
    s = RecordPolicySettings(**WINDOW, max_offset_m=5.0)
    hs = turn(15, 7.0, 12, 15)
    cs = [cand(float(t), h, east_m=10.0 * t, gps_ok=not 5 <= t < 8) for t, h in enumerate(hs)]
    whole = RecordPolicy(s)
    expected = [whole.offer(c) for c in cs]
    first = RecordPolicy(s)
    got = [first.offer(c) for c in cs[:20]]
    assert first.state.window  # cut in the middle of a window
    text = json.dumps(first.state.to_dict(), allow_nan=False)
    restored = RecordPolicy(s, PolicyState.from_dict(json.loads(text)))
    got += [restored.offer(c) for c in cs[20:]]
    assert got == expected


def test_an_old_state_without_a_window_still_loads():
    old = PolicyState().to_dict()
    del old["window"]
    assert PolicyState.from_dict(old) == PolicyState()


@pytest.mark.parametrize(
    "bad",
    [
        {"window": "x"},
        {"window": [[1.0, 2.0, 3.0]]},
        {"window": [[None, 2.0, 3.0, 4.0]]},
        {"window": [[1.0, "n", 3.0, 4.0]]},
        {"window": [[1.0, True, 3.0, 4.0]]},
        {"window": [[float(t), 0.0, 0.0, 0.0] for t in range(WINDOW_CANDIDATES + 1)]},
    ],
)
def test_state_from_dict_refuses_a_bad_window(bad):
    with pytest.raises(ValueError):
        PolicyState.from_dict(bad)


def _rec(t, heading):
    import dataclasses

    from gyrogate.bench.uplink_rig import make_record

    return dataclasses.replace(
        make_record(1, t_unix_s=t),
        lat_deg=LAT0,
        lon_deg=LON0 + 10.0 * (t - 1000) / M_PER_DEG_LON,
        speed_mps=10.0,
        heading_deg=heading,
        gps_ok=True,
    )


def test_selector_brings_back_the_candidate_before_across_calls_and_counts_it():
    sel = RecordSelector(RecordPolicySettings(**WINDOW))
    assert [r.t_unix_s for r in sel.select([_rec(1000 + t, 90.0) for t in range(10)])] == [1000]
    # The bend starts in the next call: the candidate at 1009 comes back, where it began.
    assert [r.t_unix_s for r in sel.select([_rec(1010, 100.0)])] == [1009]
    assert sel.status()["reasons"] == {"first": 1, "deviation": 1}
    assert sel.status()["saved"] == 2
