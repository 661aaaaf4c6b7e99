import tomllib
from pathlib import Path

import pytest

from gyrogate.app.config import GatewaySettings
from gyrogate.cli import main
from gyrogate.commands.config_cmd import example_toml
from gyrogate.settings import describe, load_settings

ROOT = Path(__file__).resolve().parents[1]


def test_the_example_documents_every_key_and_loads_as_the_defaults():
    text = example_toml()
    table = tomllib.loads(text)
    assert load_settings(GatewaySettings, table) == GatewaySettings()
    for path, _default, _unit, _doc in describe(GatewaySettings):
        assert path.rsplit(".", 1)[-1] in text


def test_the_shipped_example_is_the_generated_one():
    shipped = (ROOT / "systemd" / "gyrogate.example.toml").read_text()
    assert shipped == example_toml(), "regenerate: gyrogate config example > systemd/..."


def test_check_reports_every_error_with_its_path(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[imu]\nrate_hz = 5000\ncolour = "red"\n[gps]\nbaud = "fast"\n')
    assert main(["config", "check", str(bad)]) == 2
    out = capsys.readouterr().out
    assert "imu.rate_hz: 5000.0 Hz is above the maximum 819.2 Hz" in out
    assert "imu.colour: unknown key" in out
    assert "gps.baud: expected an integer" in out
    assert "3 error(s)" in out


def test_check_accepts_a_good_file_and_lists_what_differs(tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text('[vehicle]\nid = "van-7"\n')
    assert main(["config", "check", str(good)]) == 0
    out = capsys.readouterr().out
    assert "ok, 1 setting(s) differ" in out and 'vehicle.id = "van-7"' in out


def _bad_secrets(tmp_path):
    loose = tmp_path / "loose"
    loose.write_text("pw\n")
    loose.chmod(0o644)
    folder = tmp_path / "folder"
    folder.mkdir()
    return loose, folder


BAD_LINES = (
    "vehicle.id: 'car 001!' is not a vehicle id",
    "imu.rate_hz: NaN is not allowed",
    "daemon.status_interval_s: NaN is not allowed",
    "gps.baud: 9601 baud is not one of",
    "fleet.db_url: unsupported database 'mysql'",
    "uplink.mqtt.password: secret {loose}: mode 0644",
    "uplink.http.token: secret 'file:relative/token': the path must be absolute",
    "uplink.modem.password: secret {folder}: not a regular file",
    "fleet.mqtt_password: secret 'file:{missing}': {missing} does not exist",
)


def _write_bad(tmp_path):
    loose, folder = _bad_secrets(tmp_path)
    missing = tmp_path / "missing"
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[vehicle]\nid = "car 001!"\n[imu]\nrate_hz = nan\n[gps]\nbaud = 9601\n'
        "[daemon]\nstatus_interval_s = nan\n"
        f'[fleet]\ndb_url = "mysql://x"\nmqtt_password = "file:{missing}"\n'
        f'[uplink.mqtt]\npassword = "file:{loose}"\n'
        '[uplink.http]\ntoken = "file:relative/token"\n'
        f'[uplink.modem]\npassword = "file:{folder}"\n'
    )
    lines = [line.format(loose=loose, folder=folder, missing=missing) for line in BAD_LINES]
    return bad, lines


def test_check_and_run_refuse_the_same_file_with_every_error(tmp_path, capsys):
    bad, lines = _write_bad(tmp_path)
    assert main(["config", "check", str(bad)]) == 2
    out = capsys.readouterr().out
    for line in lines:
        assert line in out, line
    assert f"{len(lines)} error(s)" in out
    # run refuses it before opening anything, with the same lines, each on its own
    data = tmp_path / "data"
    run = ["run", "--config", str(bad), "--data-dir", str(data), "--run-dir", str(data)]
    assert main(run) == 2
    err = capsys.readouterr().err
    for line in lines:
        assert line in err, line
    assert not data.exists()


def test_run_on_the_emulators_refuses_nan_as_check_does(tmp_path, capsys):
    cfg = tmp_path / "sim.toml"
    cfg.write_text("[imu]\nrate_hz = nan\n[daemon]\ngps_hold_s = nan\n")
    data = tmp_path / "data"
    assert main(["run", "--sim", "paper10", "--sim-config", str(cfg), "--data-dir", str(data)]) == 2
    err = capsys.readouterr().err
    assert "imu.rate_hz: NaN is not allowed" in err and "daemon.gps_hold_s" in err
    assert "Traceback" not in err


def test_check_passes_an_owner_only_secret_file(tmp_path, capsys):
    secret = tmp_path / "pw"
    secret.write_text("s3cret\n")
    secret.chmod(0o600)
    good = tmp_path / "good.toml"
    good.write_text(f'[uplink.mqtt]\npassword = "file:{secret}"\n')
    assert main(["config", "check", str(good)]) == 0
    assert "s3cret" not in capsys.readouterr().out


@pytest.mark.parametrize("flag", ["--speed", "--duration", "--drain-s", "--start-s", "--rate-hz"])
def test_run_refuses_nan_on_its_command_line(tmp_path, flag):
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "gyrogate", "run", "--sim", "paper10", "--quiet"]
    cmd += ["--data-dir", str(tmp_path / "data"), "--duration", "2", flag, "nan"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "'nan' is not a finite number" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_check_refuses_a_magnetometer_calibration_run_could_not_load(tmp_path, capsys):
    bad_cal = tmp_path / "magcal.json"
    bad_cal.write_text('{"hard_iron_gauss": [0.1, 0.2]}', encoding="utf-8")
    for cal in (tmp_path / "missing.json", bad_cal):
        conf = tmp_path / "gyrogate.toml"
        conf.write_text(f'[estimator]\nmag_cal_file = "{cal}"\n', encoding="utf-8")
        assert main(["config", "check", str(conf)]) == 2
        out = capsys.readouterr().out
        assert "estimator.mag_cal_file:" in out and str(cal) in out
