"""bench/onair.py on a small synthetic drive (no simulator; an estimator that replays the
drive's heading): the candidates come from the daemon's Pipeline, and the scores say what
the records rebuild."""

from __future__ import annotations

import math

import numpy as np

from gyrogate.bench.onair import (
    PreparedDrive,
    apply_policy,
    held_messages,
    rebuild_scores,
    run_pipeline,
    score_policy,
)
from gyrogate.daemon.record_policy import RecordPolicySettings
from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

LAT0, LON0 = 42.6977, 23.3219
M_PER_DEG = 111_195.0


def square_drive(duration_s=400.0, rate_hz=10.0, speed_mps=10.0, leg_s=100.0):
    """Legs of leg_s at speed_mps, each followed by a 90 degree right turn taken in 5 s."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    rate = np.where((t % leg_s) >= leg_s - 5.0, 18.0, 0.0)
    heading = np.concatenate([[0.0], np.cumsum(rate[1:] * np.diff(t))]) % 360.0
    hr = np.radians(heading)
    dt = np.diff(t, prepend=t[0])
    north = np.cumsum(speed_mps * np.cos(hr) * dt)
    east = np.cumsum(speed_mps * np.sin(hr) * dt)
    lat = LAT0 + north / M_PER_DEG
    lon = LON0 + east / (M_PER_DEG * math.cos(math.radians(LAT0)))
    return t, heading, lat, lon


class Replay:
    """The estimator seam: gives the drive's own heading for each block's samples."""

    def __init__(self, series: HeadingSeries) -> None:
        self.series = series

    def update(self, imu: ImuSeries, gps: GpsSeries) -> HeadingSeries:
        s = self.series
        i = np.searchsorted(s.t_s, imu.t_s)
        return HeadingSeries(
            s.t_s[i],
            s.heading_deg[i],
            s.pitch_deg[i],
            s.roll_deg[i],
            s.bias_dps[i],
            s.heading_sigma_deg[i],
        )


def prepared(t, heading, lat, lon, speed_mps=10.0):
    n = len(t)
    hs = HeadingSeries(t, heading, np.zeros(n), np.zeros(n), np.zeros((n, 3)), np.full(n, 0.3))
    imu = ImuSeries(t, np.zeros((n, 3)), np.zeros((n, 3)), np.ones((n, 3)))
    fix = np.arange(0, n, round(1.0 / (t[1] - t[0])))
    gps = GpsSeries(
        t[fix],
        lat[fix],
        lon[fix],
        np.full(len(fix), speed_mps),
        heading[fix],
        np.ones(len(fix), bool),
    )
    records, _ = run_pipeline(imu, gps, None, estimator=Replay(hs))
    return PreparedDrive("square", None, records, t, heading, lat, lon, np.ones(n, bool))


def test_candidates_are_cut_each_second_with_the_newest_fix():
    t, heading, lat, lon = square_drive(duration_s=20.0)
    p = prepared(t, heading, lat, lon)
    assert [r.seq for r in p.records] == list(range(1, 21))  # as the store numbers them
    assert [round(r.t_unix_s, 6) for r in p.records] == [float(k) for k in range(20)]
    assert all(r.gps_ok and r.lat_deg == lat[10 * k] for k, r in enumerate(p.records))


def test_every_record_rebuilds_the_drive_and_the_policy_keeps_few():
    t, heading, lat, lon = square_drive()
    p = prepared(t, heading, lat, lon)
    all_scores = rebuild_scores(p, [r.to_wire() for r in p.records])
    assert all_scores["heading_rebuilt_within_5deg"] >= 0.99  # 1 Hz cuts each corner once
    assert all_scores["track_rebuilt_max_m"] < 1.0
    kept = apply_policy(p.records, RecordPolicySettings())
    assert len(kept) < len(p.records) / 5
    assert kept == sorted(set(kept))
    report = score_policy(p, RecordPolicySettings(), records_per_message=10)
    assert report["records"] == len(kept)
    assert report["heading_rebuilt_within_10deg"] >= 0.99
    assert report["track_rebuilt_max_m"] < 15.0
    assert report["cbor_bytes_per_driven_hour"] * 20 < report["json_1hz_bytes_per_driven_hour"]
    by_hold = report["messages_per_driven_hour_by_hold_s"]
    assert by_hold["0"] == report["records_per_driven_hour"]  # each record its own message
    assert by_hold["0"] >= by_hold["2"] >= by_hold["8"] >= by_hold["30"]


def test_a_hold_merges_records_within_it_and_a_full_batch_goes_at_once():
    t_s = [0.0, 1.0, 2.0, 3.0, 10.0, 11.0, 30.0]
    assert held_messages(t_s, 0.0) == 7
    assert held_messages(t_s, 2.0) == 4  # {0 1 2} {3} {10 11} {30}
    assert held_messages([float(i) for i in range(8)], 30.0, max_records=6) == 2
    assert held_messages([], 3.0) == 0


def test_a_policy_that_ignores_turns_is_scored_worse():
    t, heading, lat, lon = square_drive()
    p = prepared(t, heading, lat, lon)
    blind = RecordPolicySettings(min_angle_deg=180.0, min_distance_m=1e5, max_period_s=120.0)
    worse = score_policy(p, blind)
    better = score_policy(p, RecordPolicySettings())
    assert worse["heading_rebuilt_within_5deg"] < better["heading_rebuilt_within_5deg"]
    assert worse["track_rebuilt_max_m"] > better["track_rebuilt_max_m"]


def test_the_command_refuses_a_bad_setting_before_running_anything(capsys):
    from gyrogate.cli import main

    assert main(["bench", "onair", "--set", "min_angle_deg=0"]) == 2
    assert "min_angle_deg" in capsys.readouterr().err
    assert main(["bench", "onair", "--set", "no_such_key=1"]) == 2
    assert "unknown key" in capsys.readouterr().err


def test_the_opening_window_keeps_a_steady_corner_with_fewer_records():
    t, heading, lat, lon = square_drive()
    p = prepared(t, heading, lat, lon)
    window = RecordPolicySettings(max_deviation_deg=4.0, max_offset_m=4.0, max_period_s=60.0)
    angle = score_policy(p, RecordPolicySettings(max_period_s=60.0))
    scores = score_policy(p, window)
    assert scores["records"] < angle["records"]
    assert scores["heading_rebuilt_within_5deg"] >= 0.98
    assert scores["heading_rebuilt_within_10deg"] >= 0.99
    assert scores["track_sampling_max_m"] < 5.0
