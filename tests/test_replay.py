"""`gyrogate replay` end to end on small CSV files."""

import json
import math

import numpy as np
import pytest

from gyrogate.cli import main
from gyrogate.csvio import read_heading_csv, read_imu_csv, write_imu_csv
from gyrogate.records import ImuSeries

FIELD_NED = np.array([0.2409, 0.0182, 0.4101])


def write_turning_imu(
    path,
    rate_hz=40.0,
    seconds=20.0,
    yaw_rate_dps=10.0,
    jitter_s=0.0,
    gap=None,
    mag_loss=None,
    seed=0,
):
    """Level car at rest 6 s (the static calibration takes 5), then turning right at a constant
    rate; exact sensors."""
    rng = np.random.default_rng(seed)
    n = int(rate_hz * seconds)
    t = np.arange(n) / rate_hz + rng.uniform(0.0, jitter_s, n)
    t.sort()
    if gap is not None:
        t[t >= gap[0]] += gap[1]
    rate = np.where(t >= 6.0, yaw_rate_dps, 0.0)
    psi = np.deg2rad(np.where(t >= 6.0, (t - 6.0) * yaw_rate_dps, 0.0))
    gyro = np.column_stack([np.zeros(n), np.zeros(n), rate])
    accel = np.tile([0.0, 0.0, -1.0], (n, 1))
    # level: body = Rz(psi)^T field
    mag = np.column_stack(
        [
            np.cos(psi) * FIELD_NED[0] + np.sin(psi) * FIELD_NED[1],
            -np.sin(psi) * FIELD_NED[0] + np.cos(psi) * FIELD_NED[1],
            np.full(n, FIELD_NED[2]),
        ]
    )
    if mag_loss is not None:
        mag[(t >= mag_loss[0]) & (t < mag_loss[1])] = np.nan
    write_imu_csv(path, ImuSeries(t, gyro, accel, mag))
    return t, np.rad2deg(psi)


def test_replay_each_baseline_at_40_hz_with_jitter(tmp_path):
    t, psi = write_turning_imu(tmp_path / "imu.csv", jitter_s=0.004)
    decl = math.degrees(math.atan2(FIELD_NED[1], FIELD_NED[0]))
    for method in ("raw", "static", "paper"):
        out = tmp_path / f"{method}.csv"
        rc = main(
            [
                "replay",
                "--imu",
                str(tmp_path / "imu.csv"),
                "--method",
                method,
                "--declination",
                f"{decl:.6f}",
                "--out",
                str(out),
            ]
        )
        assert rc == 0
        h = read_heading_csv(out)
        assert len(h) == len(t)
        err = (h.heading_deg - psi + 180.0) % 360.0 - 180.0
        # 14 s at 10 deg/s crosses north once; trapezoid on a step rate: < 0.2 deg
        assert np.abs(err).max() < 0.3, method


def test_replay_at_240_hz_with_a_gap_and_lost_magnetometer(tmp_path):
    t, psi = write_turning_imu(
        tmp_path / "imu.csv", rate_hz=240.0, seconds=12.0, gap=(9.0, 3.0), mag_loss=(7.0, 9.0)
    )
    out = tmp_path / "h.csv"
    assert (
        main(
            [
                "replay",
                "--imu",
                str(tmp_path / "imu.csv"),
                "--method",
                "paper",
                "--param",
                "static_samples=240",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    h = read_heading_csv(out)
    assert np.isfinite(h.heading_deg).all()
    # no compass between 7 and 9 s while turning: the gyro carries the heading
    lost = (t >= 7.0) & (t < 9.0)
    decl = math.degrees(math.atan2(FIELD_NED[1], FIELD_NED[0]))
    err = (h.heading_deg + decl - psi + 180.0) % 360.0 - 180.0  # no --declination: magnetic
    assert np.abs(err[lost]).max() < 0.3
    # after the 3 s gap the heading is re-aligned to the compass, not integrated across it
    assert np.abs(err[t > 12.0]).max() < 0.5


def test_mag_calibration_is_applied(tmp_path):
    write_turning_imu(tmp_path / "clean.csv", seconds=10.0)
    # a distorted copy: m = S^-1 m_true + h, so the calibration S (m - h) recovers m_true

    imu = read_imu_csv(tmp_path / "clean.csv")
    h_iron = np.array([0.1, -0.05, 0.02])
    s_iron = np.array([[1.2, 0.1, 0.0], [0.1, 0.8, 0.0], [0.0, 0.0, 1.0]])
    imu.mag_gauss = imu.mag_gauss @ np.linalg.inv(s_iron).T + h_iron
    write_imu_csv(tmp_path / "imu.csv", imu)
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"hard_iron_gauss": h_iron.tolist(), "soft_iron": s_iron.tolist()}))
    common = ["replay", "--imu", str(tmp_path / "imu.csv"), "--method", "raw"]
    assert main([*common, "--mag-cal", str(cal), "--out", str(tmp_path / "a.csv")]) == 0
    assert main([*common, "--out", str(tmp_path / "b.csv")]) == 0
    decl = math.degrees(math.atan2(FIELD_NED[1], FIELD_NED[0]))
    start_cal = read_heading_csv(tmp_path / "a.csv").heading_deg[0]
    start_raw = read_heading_csv(tmp_path / "b.csv").heading_deg[0]
    assert abs((start_cal + decl + 180.0) % 360.0 - 180.0) < 1e-3  # true start heading 0
    assert abs((start_raw + decl + 180.0) % 360.0 - 180.0) > 5.0  # the iron really matters


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        ("", "empty file"),
        ("t,gx,gy\n", "missing column"),
        ("t,gx,gy,gz,ax,ay,az,mx,my,mz\n", "no samples"),
        ("t,gx,gy,gz,ax,ay,az,mx,my,mz\n0,a,0,0,0,0,-1,,,\n", "not a number"),
        ("t,gx,gy,gz,ax,ay,az,mx,my,mz\n1,0,0,0,0,0,-1,,,\n0,0,0,0,0,0,-1,,,\n", "backwards"),
    ],
)
def test_bad_imu_files_exit_2_with_a_reason(tmp_path, capsys, content, reason):
    f = tmp_path / "imu.csv"
    f.write_text(content)
    rc = main(["replay", "--imu", str(f), "--method", "raw", "--out", str(tmp_path / "h.csv")])
    assert rc == 2
    err = capsys.readouterr().err
    assert reason in err and err.count("\n") == 1


@pytest.mark.parametrize(
    ("cal", "reason"),
    [
        ("not json", "not a JSON"),
        ('{"hard_iron_gauss": [1, 2]}', "3 finite numbers"),
        ('{"soft_iron": [[1, 0, 0], [0, 1, 0]]}', "3x3"),
        ('{"other": 1}', "neither"),
    ],
)
def test_bad_calibration_and_options_exit_2(tmp_path, capsys, cal, reason):
    write_turning_imu(tmp_path / "imu.csv", seconds=1.0)
    (tmp_path / "cal.json").write_text(cal)
    rc = main(
        [
            "replay",
            "--imu",
            str(tmp_path / "imu.csv"),
            "--method",
            "raw",
            "--mag-cal",
            str(tmp_path / "cal.json"),
            "--out",
            str(tmp_path / "h.csv"),
        ]
    )
    assert rc == 2 and reason in capsys.readouterr().err


def test_unknown_method_and_parameter_exit_2(tmp_path, capsys):
    write_turning_imu(tmp_path / "imu.csv", seconds=1.0)
    base = ["replay", "--imu", str(tmp_path / "imu.csv"), "--out", str(tmp_path / "h.csv")]
    assert main([*base, "--method", "kalman"]) == 2
    assert "unknown method" in capsys.readouterr().err
    assert main([*base, "--method", "paper", "--param", "gain=2"]) == 2
    assert "gain" in capsys.readouterr().err
    assert main([*base, "--method", "raw", "--param", "oops"]) == 2
    assert "NAME=VALUE" in capsys.readouterr().err


def test_a_given_mounting_takes_the_samples_into_the_cars_axes(tmp_path, capsys):
    # The same drive recorded by a sensor mounted upside down (its y and z flipped) and
    # replayed with --mounting 180,0,0 gives the heading of the upright recording.
    write_turning_imu(tmp_path / "imu.csv", seconds=12.0)
    imu = read_imu_csv(tmp_path / "imu.csv")
    flip = np.array([1.0, -1.0, -1.0])
    write_imu_csv(
        tmp_path / "flipped.csv",
        ImuSeries(imu.t_s, imu.gyro_dps * flip, imu.accel_g * flip, imu.mag_gauss * flip),
    )
    common = ["replay", "--method", "fused", "--declination", "0"]
    upright = tmp_path / "a.csv"
    flipped = tmp_path / "b.csv"
    imu_a = ["--imu", str(tmp_path / "imu.csv"), "--mounting", "0,0,0"]
    imu_b = ["--imu", str(tmp_path / "flipped.csv"), "--mounting", "180,0,0"]
    assert main([*common, *imu_a, "--out", str(upright)]) == 0
    assert main([*common, *imu_b, "--out", str(flipped)]) == 0
    a, b = read_heading_csv(upright), read_heading_csv(flipped)
    np.testing.assert_allclose(b.heading_deg, a.heading_deg, atol=1e-6)
    assert main([*common, *imu_a[:2], "--mounting", "1,2", "--out", str(upright)]) == 2
    assert "--mounting" in capsys.readouterr().err
