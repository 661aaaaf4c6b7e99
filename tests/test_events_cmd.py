"""`gyrogate events` over CSV recordings: the listing, events.csv, and one line on bad input."""

from __future__ import annotations

import csv
import math

import numpy as np

from gyrogate.cli import main
from gyrogate.csvio import write_gps_csv, write_heading_csv, write_imu_csv
from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

G0 = 9.80665


def _recording(tmp_path):
    """20 s at 240 Hz: a braking at 0.5 g from 15 m/s at 10 s, a 4 g knock at 5 s; 1 Hz GPS."""
    t = np.arange(20 * 240) / 240.0
    accel = np.tile([0.0, 0.0, -1.0], (len(t), 1))
    stop_s = 15.0 / (0.5 * G0)
    accel[(t >= 10.0) & (t < 10.0 + stop_s), 0] -= 0.5
    u = (t - 5.0) / 0.05
    accel[:, 1] += np.where((u >= 0) & (u <= 1), 4.0 * np.sin(math.pi * np.clip(u, 0, 1)), 0)
    zeros = np.zeros((len(t), 3))
    write_imu_csv(tmp_path / "imu.csv", ImuSeries(t, zeros, accel, zeros))
    gt = np.arange(20.0)
    speed = np.clip(15.0 - np.clip(gt - 10.0, 0, None) * 0.5 * G0, 0, None)
    n = len(gt)
    gps = GpsSeries(gt, np.full(n, 42.7), np.full(n, 23.3), speed, np.zeros(n), np.ones(n, bool))
    write_gps_csv(tmp_path / "gps.csv", gps)


def test_events_lists_and_writes_csv(tmp_path, capsys):
    _recording(tmp_path)
    out = tmp_path / "events.csv"
    code = main(
        ["events", "--imu", str(tmp_path / "imu.csv"), "--gps", str(tmp_path / "gps.csv"),
         "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    text = capsys.readouterr().out
    assert text.splitlines()[0] == "2 events in 20.0 s"
    assert "impact" in text and "braking" in text and "15.0 -> 0.0 m/s" in text
    rows = list(csv.DictReader(out.open()))
    assert [r["kind"] for r in rows] == ["impact", "braking"]
    assert rows[1]["gps_checked"] == "1" and float(rows[1]["lat_deg"]) == 42.7
    assert abs(float(rows[0]["peak_g"]) - 4.0) < 0.1 and rows[0]["saturated"] == "0"


def test_events_settings_and_bad_input(tmp_path, capsys):
    _recording(tmp_path)
    imu = str(tmp_path / "imu.csv")
    assert main(["events", "--imu", imu, "--set", "impact_g=5"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "1 events in 20.0 s"
    for argv, says in [
        (["--imu", str(tmp_path / "none.csv")], "no such file"),
        (["--imu", imu, "--set", "brake=1"], "unknown setting brake"),
        (["--imu", imu, "--set", "braking_g=x"], "is not a number"),
        (["--imu", imu, "--set", "braking_g=-1"], "below the minimum"),
    ]:
        assert main(["events", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0] and err[0].startswith("gyrogate events: ")


def test_events_take_the_heading_from_a_replay(tmp_path, capsys):
    _recording(tmp_path)
    t = np.arange(0.0, 20.0, 0.5)
    # turning through north, and no heading yet for the first second
    heading = (350.0 + t) % 360.0
    heading[t < 1.0] = np.nan
    n = len(t)
    nan = np.full(n, np.nan)
    write_heading_csv(
        tmp_path / "heading.csv", HeadingSeries(t, heading, nan, nan, np.zeros((n, 3)), nan)
    )
    out = tmp_path / "events.csv"
    argv = ["events", "--imu", str(tmp_path / "imu.csv")]
    argv += ["--heading", str(tmp_path / "heading.csv")]
    assert main([*argv, "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [round(float(r["heading_deg"])) for r in rows] == [355, 0]
