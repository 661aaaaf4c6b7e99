"""`gyrogate report`: the PNG is written, with the panels the data supports."""

import numpy as np
import pytest

from gyrogate.app.report import Truth, _broken_at_wraps, compute_report, plot_report
from gyrogate.bench.synthetic import clean_drive
from gyrogate.cli import main
from gyrogate.csvio import write_columns, write_gps_csv, write_imu_csv
from gyrogate.progress import ProgressBar

pytest.importorskip("matplotlib")

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _drive_files(tmp_path):
    d = clean_drive(duration_s=40.0, rate_hz=50.0, speed_mps=5.0, initial_heading_deg=350.0)
    write_imu_csv(tmp_path / "imu.csv", d.imu)
    write_gps_csv(tmp_path / "gps.csv", d.gps)
    n = len(d.imu)
    write_columns(
        tmp_path / "truth.csv",
        {
            "t": d.imu.t_s,
            "heading_deg": d.truth_heading_deg,
            "bias_x_dps": np.zeros(n),
            "bias_y_dps": np.zeros(n),
            "bias_z_dps": np.zeros(n),
        },
        {},
    )
    return d


def test_report_png_from_the_command_line(tmp_path, capsys):
    d = _drive_files(tmp_path)
    out = tmp_path / "report.png"
    args = ["report", "--imu", str(tmp_path / "imu.csv"), "--gps", str(tmp_path / "gps.csv")]
    args += ["--truth", str(tmp_path / "truth.csv"), "--methods", "raw", "--out", str(out)]
    args += ["--declination", str(d.declination_deg)]
    assert main(args) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert "raw" in capsys.readouterr().out


def test_report_data_uses_the_declination_for_the_compass():
    d = clean_drive(duration_s=20.0, rate_hz=50.0, speed_mps=0.0, initial_heading_deg=100.0)
    data = compute_report(d.imu, d.gps, None, [], d.declination_deg, progress=False)
    # Level and at rest with an exact field: the compass is the true heading.
    assert np.abs(data.compass_deg - 100.0).max() < 0.5
    assert data.methods == {}


def test_unavailable_method_is_named_not_fatal(tmp_path, monkeypatch):
    from gyrogate.estimator import api

    monkeypatch.setitem(api.METHODS, "nosuch", "gyrogate.estimator.nosuch:Nope")
    d = clean_drive(duration_s=15.0, rate_hz=50.0)
    data = compute_report(d.imu, d.gps, Truth(d.imu.t_s, d.truth_heading_deg), ["nosuch"], 0.0)
    assert "nosuch" in data.skipped
    plot_report(data, tmp_path / "r.png", "t")
    assert (tmp_path / "r.png").read_bytes()[:8] == PNG_MAGIC


def test_wrapped_heading_breaks_at_north():
    y = _broken_at_wraps(np.array([350.0, 355.0, 2.0, 8.0]))
    assert np.isnan(y[2]) and y[3] == 8.0


def test_progress_bar_lines_off_a_terminal():
    import io

    stream = io.StringIO()
    bar = ProgressBar(100_000, label="x", stream=stream, every_fraction=0.5)
    for _ in range(10):
        bar.advance(10_000)
    bar.close()
    assert stream.getvalue().splitlines() == ["x: 10%", "x: 50%", "x: 100%"]
