import json

import numpy as np
import pytest

from gyrogate.cli import main
from gyrogate.csvio import write_imu_csv
from gyrogate.estimator.magcal import CalibrationRefused, calibrate
from gyrogate.records import ImuSeries

FIELD_NED = np.array([0.2409, 0.0182, 0.4101])
HARD = np.array([0.08, -0.05, 0.03])
SOFT_DISTORTION = np.array([[1.10, 0.05, 0.02], [0.05, 0.92, -0.03], [0.02, -0.03, 1.04]])


def rot_body_from_ned(yaw, pitch, roll):
    cy, sy, cp, sp, cr, sr = (
        np.cos(yaw),
        np.sin(yaw),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(roll),
        np.sin(roll),
    )
    rz = np.array([[cy, sy, 0], [-sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, -sp], [0, 1, 0], [sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, sr], [0, -sr, cr]])
    return rx @ ry @ rz


def measure(attitudes, noise_gauss=0.0005, seed=0):
    rng = np.random.default_rng(seed)
    true = np.array([rot_body_from_ned(*a) @ FIELD_NED for a in attitudes])
    return true, true @ SOFT_DISTORTION.T + HARD + rng.normal(0, noise_gauss, true.shape)


def test_ellipsoid_recovers_hard_and_soft_iron_from_many_attitudes():
    rng = np.random.default_rng(1)
    att = np.column_stack(
        [
            rng.uniform(-np.pi, np.pi, 3000),
            rng.uniform(-1.2, 1.2, 3000),
            rng.uniform(-np.pi, np.pi, 3000),
        ]
    )
    true, raw = measure(att)
    cal = calibrate(raw)
    assert cal.method == "ellipsoid"
    assert np.allclose(cal.hard_iron_gauss, HARD, atol=0.002)
    fixed = cal.apply(raw)
    # Calibrated samples lie on a sphere: norms within noise of the radius.
    assert np.std(np.linalg.norm(fixed, axis=1)) < 0.002
    assert cal.residual_percent < 0.5
    # The calibrated field is the true one up to a rotation and a scale: angles between
    # samples are preserved.
    cos_true = (
        np.sum(true[:-1] * true[1:], 1)
        / np.linalg.norm(true[:-1], axis=1)
        / np.linalg.norm(true[1:], axis=1)
    )
    cos_cal = (
        np.sum(fixed[:-1] * fixed[1:], 1)
        / np.linalg.norm(fixed[:-1], axis=1)
        / np.linalg.norm(fixed[1:], axis=1)
    )
    assert np.max(np.abs(cos_true - cos_cal)) < 0.01


def circles(n=2000, turns=3.0):
    yaw = np.linspace(0, 2 * np.pi * turns, n)
    return np.column_stack([yaw, np.full(n, 0.01), np.full(n, -0.02)])


def test_a_car_driving_circles_gets_the_horizontal_fit():
    attitudes = circles()
    _, raw = measure(attitudes)
    cal = calibrate(raw)
    assert cal.method == "horizontal"
    # Level circles see hard iron plus the vertical field leaking through soft iron and tilt:
    # one constant offset, the centre of the samples over whole turns.
    effective_offset = raw[:-1, :2].mean(axis=0)
    assert not np.allclose(effective_offset, 0, atol=0.05)
    assert np.allclose(cal.hard_iron_gauss[:2], effective_offset, atol=0.002)
    fixed = cal.apply(raw)
    # Magnetic heading of the car: its yaw less the field's own declination.
    heading_true = np.degrees(attitudes[:, 0] - np.arctan2(FIELD_NED[1], FIELD_NED[0]))
    heading_cal = np.degrees(np.arctan2(-fixed[:, 1], fixed[:, 0]))
    err = (heading_cal - heading_true + 180) % 360 - 180
    # Up to a constant rotation (absorbed into the mounting / declination offset).
    assert np.max(np.abs(err - np.median(err))) < 0.5
    assert cal.sectors_covered == 12


def test_refusals_say_why():
    _, straight = measure(np.column_stack([np.full(500, 0.3), np.zeros(500), np.zeros(500)]))
    with pytest.raises(CalibrationRefused, match="barely changes"):
        calibrate(straight)
    _, circle = measure(circles())
    with pytest.raises(CalibrationRefused, match="too few attitudes"):
        calibrate(circle, "ellipsoid")
    with pytest.raises(CalibrationRefused, match="only 10"):
        calibrate(circle[:10])
    _, half = measure(circles(turns=0.5))
    with pytest.raises(CalibrationRefused, match="deg of heading"):
        calibrate(half)


def test_cli_writes_a_file_replay_can_read(tmp_path, capsys):
    _, raw = measure(circles())
    n = len(raw)
    imu = ImuSeries(np.arange(n) / 40.0, np.zeros((n, 3)), np.tile([0, 0, -1.0], (n, 1)), raw)
    write_imu_csv(tmp_path / "imu.csv", imu)
    out = tmp_path / "cal.json"
    assert main(["calibrate", "mag", "--imu", str(tmp_path / "imu.csv"), "--out", str(out)]) == 0
    assert "horizontal fit" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    from gyrogate.magcal_file import load_mag_calibration

    hard, soft = load_mag_calibration(out)
    assert hard == pytest.approx(doc["hard_iron_gauss"]) and len(soft) == 3
    # Refused: nothing written, exit 2, one line.
    imu.mag_gauss[:] = np.nan
    write_imu_csv(tmp_path / "bad.csv", imu)
    bad = tmp_path / "bad.json"
    assert main(["calibrate", "mag", "--imu", str(tmp_path / "bad.csv"), "--out", str(bad)]) == 2
    assert not bad.exists()
    assert "no calibration written" in capsys.readouterr().err
