import numpy as np
import pytest

from gyrogate import csvio
from gyrogate.cli import main

SHORT = """
name = "short"
duration_s = 30.0
standstill_s = 5.0
[gps]
rate_hz = 2.0
outages = [{ t_s = 20.0, duration_s = 5.0 }]
[mag]
dropouts = [{ t_s = 10.0, duration_s = 2.0 }]
"""


def test_sim_drive_writes_the_replay_files_and_a_summary(tmp_path, capsys):
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT)
    out = tmp_path / "out"
    rc = main(["sim", "drive", "--scenario", str(scenario), "--out", str(out), "--seed", "3"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "raw" in text and "static" in text and str(out / "imu.csv") in text
    imu = csvio.read_imu_csv(out / "imu.csv")
    gps = csvio.read_gps_csv(out / "gps.csv")
    assert len(imu) == 30 * 240 + 1
    assert np.diff(imu.t_s) == pytest.approx(1 / 240, abs=1e-6)
    lost = np.isnan(imu.mag_gauss).all(axis=1)
    assert lost.sum() == 2 * 240
    assert len(gps) == 61 and (~gps.valid).sum() == 10
    truth = csvio.read_table(
        out / "truth.csv",
        [
            "t",
            "heading_deg",
            "pitch_deg",
            "roll_deg",
            "lat",
            "lon",
            "speed_mps",
            "bias_x_dps",
            "bias_y_dps",
            "bias_z_dps",
            "mag_lost",
            "gps_outage",
        ],
    )
    assert len(truth["t"]) == len(imu)
    assert truth["mag_lost"].sum() == lost.sum()
    assert np.all((truth["heading_deg"] >= 0) & (truth["heading_deg"] < 360))
    # static part at rest: the gyro reads the true bias plus noise
    bias_z = truth["bias_z_dps"][:1200].mean()
    assert imu.gyro_dps[:1200, 2].mean() == pytest.approx(bias_z, abs=0.05)


def test_sim_drive_by_name_with_rate_and_clean(tmp_path, capsys):
    out = tmp_path / "p"
    assert (
        main(
            [
                "sim",
                "drive",
                "--scenario",
                "clean10",
                "--out",
                str(out),
                "--rate-hz",
                "50",
                "--clean",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "clean10" in text
    imu = csvio.read_imu_csv(out / "imu.csv")
    assert len(imu) == 600 * 50 + 1


def test_bad_scenario_name_exits_2_with_the_reason(tmp_path, capsys):
    rc = main(["sim", "drive", "--scenario", "nowhere", "--out", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'nowhere'" in err and "paper10" in err


def test_unknown_key_exits_2_naming_the_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[gps]\nrate = 3\n")
    assert main(["sim", "drive", "--scenario", str(bad), "--out", str(tmp_path)]) == 2
    assert "gps.rate: unknown key" in capsys.readouterr().err


def test_bad_rate_exits_2(tmp_path, capsys):
    rc = main(
        ["sim", "drive", "--scenario", "paper10", "--out", str(tmp_path), "--rate-hz", "5000"]
    )
    assert rc == 2
    assert "--rate-hz" in capsys.readouterr().err


def test_sim_scenarios_lists_the_shipped_ones_and_their_keys(capsys):
    assert main(["sim", "scenarios"]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert {"paper10", "city30", "long60", "clean10"} <= set(names)
    assert main(["sim", "scenarios", "--keys"]) == 0
    assert "imu.gyro.noise_density_dps_rthz = 0.05 [deg/s/sqrt(Hz)]" in capsys.readouterr().out


def test_an_unusable_output_directory_exits_2_before_simulating(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    rc = main(["sim", "drive", "--scenario", "long60", "--out", str(blocker / "sub")])
    assert rc == 2
    assert "--out" in capsys.readouterr().err


def test_sim_drive_with_the_sensor_mounted_upside_down(tmp_path, capsys):
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT)
    upright, flipped = tmp_path / "a", tmp_path / "b"
    base = ["sim", "drive", "--scenario", str(scenario), "--clean", "--rate-hz", "50"]
    assert main([*base, "--out", str(upright)]) == 0
    assert main([*base, "--out", str(flipped), "--mount-rpy", "180,0,0"]) == 0
    a = csvio.read_imu_csv(upright / "imu.csv")
    b = csvio.read_imu_csv(flipped / "imu.csv")
    # Upside down: the sensor's y and z are the car's, reversed; its x is the car's.
    np.testing.assert_allclose(b.accel_g, a.accel_g * [1.0, -1.0, -1.0], atol=2e-3)
    np.testing.assert_allclose(b.gyro_dps, a.gyro_dps * [1.0, -1.0, -1.0], atol=0.06)
    assert b.accel_g[0, 2] == pytest.approx(1.0, abs=0.01)
    assert main([*base, "--out", str(flipped), "--mount-rpy", "1,2"]) == 2
    assert "--mount-rpy" in capsys.readouterr().err
