"""Heading scores, the masked-GPS protocol, the side-by-side runner and `gyrogate bench heading`."""

import json

import numpy as np
import pytest

from gyrogate.bench import compare
from gyrogate.bench.drives import fit_horizontal_mag, synthetic_clean_drive
from gyrogate.bench.heading import (
    in_windows,
    mask_windows,
    masked_gps,
    score_against_course,
    score_against_truth,
    scoring_start,
    sigma_coverage,
    time_to_within,
)
from gyrogate.bench.peers import peer_available
from gyrogate.cli import main
from gyrogate.records import GpsSeries


def _gps(t, cog, speed=10.0):
    n = len(t)
    return GpsSeries(
        np.asarray(t, float),
        np.full(n, 42.0),
        np.full(n, -71.0),
        np.full(n, speed),
        np.asarray(cog, float) % 360,
        np.ones(n, dtype=bool),
    )


def test_truth_score_wraps_and_skips_the_first_10_s():
    t = np.arange(0, 700, 0.5)
    truth = np.mod(t * 3.0, 360.0)
    est = np.mod(truth + 2.0, 360.0)  # crosses 0/360 as truth passes 358
    est[t < 10] = truth[t < 10] + 90  # settling: not scored
    s = score_against_truth(t, est, t, truth)
    assert s.rms_deg == pytest.approx(2.0) and s.max_deg == pytest.approx(2.0)
    assert s.at_min[5] == pytest.approx(2.0) and s.at_min[10] == pytest.approx(2.0)
    assert s.at_min[30] is None and s.at_min[60] is None
    assert s.samples == int((t >= 10).sum())


def test_truth_at_other_times_is_interpolated_through_north():
    t = np.array([0.0, 20.0, 21.0, 22.0])
    s = score_against_truth(t, [0.0, 359.0, 0.0, 1.0], [0.0, 20.0, 22.0], [0.0, 359.0, 1.0])
    assert s.max_deg == pytest.approx(0.0, abs=1e-9)


def test_course_score_removes_each_methods_own_offset():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 600.0, 1.0)
    cog = np.mod(t * 1.5, 360)
    gps = _gps(t, cog)
    gps.speed_mps[::4] = 2.0  # too slow to trust: not scored
    noise = rng.normal(0, 1.0, len(t))
    s = score_against_course(t, np.mod(cog + 20.0 + noise, 360), gps)
    assert s.offset_deg == pytest.approx(20.0, abs=0.3)
    assert s.rms_deg == pytest.approx(1.0, abs=0.15)
    assert s.rms_abs_deg == pytest.approx(20.0, abs=0.5)
    assert s.samples == int(((t >= 10) & (gps.speed_mps > 4)).sum())


def test_masked_protocol_windows():
    t = np.arange(100.0, 700.0, 1.0)
    gps = _gps(t, np.zeros(len(t)))
    windows = mask_windows(gps)
    assert windows[:2] == [(160.0, 220.0), (280.0, 340.0)]
    fed = masked_gps(gps, windows)
    inside = in_windows(t, windows)
    assert inside.sum() == 5 * 60
    assert not fed.valid[inside].any() and fed.valid[~inside].all()
    assert np.isnan(fed.cog_deg[inside]).all() and np.isnan(fed.lat_deg[inside]).all()
    assert gps.valid.all()  # the reference keeps every fix


def test_horizontal_mag_fit_recovers_hard_and_soft_iron():
    ang = np.linspace(0, 6 * np.pi, 900)
    true = np.column_stack([0.2 * np.cos(ang), 0.2 * np.sin(ang), np.full(len(ang), 0.45)])
    soft = np.array([[1.2, 0.1, 0], [0.1, 0.8, 0], [0, 0, 1]])
    hard = np.array([0.05, -0.03, 0.0])
    measured = true @ soft.T + hard
    h, s = fit_horizontal_mag(measured)
    cal = (measured - h) @ s.T
    r = np.hypot(cal[:, 0], cal[:, 1])
    assert h[:2] == pytest.approx(hard[:2], abs=1e-6)
    assert r.std() / r.mean() < 1e-6


def test_missing_method_is_skipped_with_a_reason(monkeypatch):
    monkeypatch.setitem(compare.METHODS, "nosuch", "gyrogate.estimator.nosuch:Nope")
    drive = synthetic_clean_drive()
    results = compare.run_drive(drive, ["nosuch"], [])
    assert results[0].skipped and "gyrogate.estimator.nosuch" in results[0].skipped


@pytest.mark.skipif(not peer_available("vqf"), reason="bench extra missing")
def test_command_json_last_line(capsys):
    rc = main(
        ["bench", "heading", "--drives", "exact", "--methods", "raw", "--peers", "vqf", "--json"]
    )
    assert rc == 0
    out = capsys.readouterr().out.strip().splitlines()
    report = json.loads(out[-1])
    clean = report["drives"]["exact"]["fed"]["-"]
    assert clean["scoring"] == "truth"
    # No bias, no noise: the raw gyro integral is exact to the integration step.
    assert clean["methods"]["raw"]["rms_deg"] < 0.1
    # VQF is magnetometer-aided, so turns at 2 m/s tilt it a little; a frame error would not.
    assert clean["methods"]["vqf"]["rms_deg"] < 2.0
    for key in ("rms_deg", "max_deg", "us_per_sample"):
        assert clean["methods"]["vqf"][key] is not None


def test_unknown_method_is_a_usage_error():
    assert main(["bench", "heading", "--methods", "bogus"]) == 2


def test_clean_falls_back_to_the_exact_drive(monkeypatch):
    from gyrogate.bench import drives

    monkeypatch.setattr(drives, "_sim_scenarios", lambda: [])
    drive = drives.get_drive("clean", None)
    assert drive.name == "clean" and drive.scoring == "truth"


def test_simulated_drive_magnetometer_calibrated_with_the_true_iron(tmp_path):
    pytest.importorskip("gyrogate.sim.world")
    scenario = tmp_path / "short.toml"
    scenario.write_text(
        'name = "short"\nseed = 5\nduration_s = 40.0\nstandstill_s = 5.0\n'
        "[mag]\nhard_iron_gauss = 0.08\nsoft_iron = 0.1\n"
    )
    from gyrogate.bench.drives import get_drive

    cal = get_drive(str(scenario), None)
    raw = get_drive(str(scenario), None, calibrate_mag=False)
    assert cal.scoring == "truth" and cal.declination_deg is not None
    norm_cal = np.linalg.norm(cal.imu.mag_gauss, axis=1)
    norm_raw = np.linalg.norm(raw.imu.mag_gauss, axis=1)
    ok = np.isfinite(norm_cal)
    # Without iron the measured field has the local magnitude (up to noise and quantisation).
    assert np.abs(norm_cal[ok] - cal.mag_field_gauss).max() < 0.01
    assert np.abs(norm_raw[ok] - cal.mag_field_gauss).max() > 0.02


def test_sigma_coverage_counts_errors_inside_two_and_three_sigma():
    err = np.array([0.5, 1.5, 2.5, -3.5, np.nan])
    sigma = np.full(5, 1.0)
    assert sigma_coverage(err, sigma) == (pytest.approx(0.5), pytest.approx(0.75))
    # A known error with an unknown sigma is not covered; no sigma at all is not scored.
    sigma[0] = np.nan
    assert sigma_coverage(err, sigma)[0] == pytest.approx(0.25)
    assert sigma_coverage(err, None) == (None, None)
    assert sigma_coverage(err, np.full(5, np.nan)) == (None, None)


def test_overconfident_sigma_fails_the_coverage():
    # An 18 deg error reported with sigma 1.7 (the case of a hole in the IMU stream) must show.
    rng = np.random.default_rng(1)
    err = rng.normal(0.0, 1.0, 10_000)
    err[:1000] = 18.0
    c2, c3 = sigma_coverage(err, np.full(err.size, 1.0))
    assert c2 < 0.9 and c3 < 0.91


def test_time_to_within_needs_the_error_to_stay_inside():
    t = np.arange(0.0, 100.0, 0.5)
    err = np.where(t < 12.0, 4.0, 0.3)
    err[t == 20.0] = 1.5  # one excursion restarts the clock
    assert time_to_within(t, err, 1.0, 30.0) == pytest.approx(20.5)
    assert time_to_within(t, np.full(t.size, 2.0)) is None


def test_every_method_scored_from_the_first_fast_fix():
    t = np.arange(0.0, 100.0, 1.0)
    gps = _gps(t, np.zeros(t.size), speed=2.0)
    assert scoring_start(0.0, gps) == pytest.approx(10.0)  # never fast: skip from the start
    gps.speed_mps[30:] = 8.0
    gps.valid[30] = False
    assert scoring_start(0.0, gps) == pytest.approx(41.0)


def test_masked_protocol_scores_truth_inside_the_windows_only():
    from gyrogate.bench.drives import under_protocol

    drive = synthetic_clean_drive()
    masked = under_protocol(drive, "masked")
    assert masked.protocol == "masked" and masked.windows
    assert not masked.gps_fed.valid[in_windows(masked.gps_fed.t_s, masked.windows)].any()
    assert under_protocol(masked, "fed").windows is None
    # An estimate wrong only outside the windows scores perfect under masked.
    from gyrogate.records import HeadingSeries

    t = drive.imu.t_s
    wrong = np.where(in_windows(t, masked.windows), drive.truth_heading_deg, 0.0)
    nan = np.full(t.size, np.nan)
    series = HeadingSeries(t, wrong, nan, nan, np.full((t.size, 3), np.nan), nan)
    assert compare.score_series(masked, series).max_deg == pytest.approx(0.0, abs=1e-9)
    assert compare.score_series(drive, series).max_deg > 10.0


def test_command_names_seeds_and_protocols(tmp_path, capsys):
    out = tmp_path / "h.json"
    rc = main(
        [
            "bench",
            "heading",
            "--drives",
            "exact",
            "--methods",
            "raw,fused",
            "--peers",
            "",
            "--seeds",
            "101,102",
            "--out",
            str(out),
            "--json",
        ]
    )
    assert rc == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report == json.loads(out.read_text())
    assert report["seeds"] == [101, 102] and 101 not in report["tuning_seeds"]
    exact = report["drives"]["exact"]
    assert set(exact) == {"fed", "masked"}
    assert exact["masked"]["-"]["gps_aided"] == {"raw": False, "fused": True}
    summary = report["summary"]["exact"]["masked"]["fused"]
    assert summary["seeds"] == 1 and summary["rms_worst_deg"] is not None
    assert "within_2sigma_worst" in summary and "t_to_1deg_worst_s" in summary
    # The README's tables come from the saved report, with a GPS column.
    rc = main(["bench", "heading", "--tables", str(out)])
    tables = capsys.readouterr().out
    assert rc == 0 and "GPS masked" in tables and "| fused | yes |" in tables
    assert "| raw | no |" in tables
