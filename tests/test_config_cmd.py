import tomllib
from pathlib import Path

from gyrogate.cli import main
from gyrogate.commands.config_cmd import example_toml
from gyrogate.config import GatewaySettings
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
