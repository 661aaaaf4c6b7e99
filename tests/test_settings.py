import pytest

from gyrogate.config import GatewaySettings
from gyrogate.settings import ConfigError, describe, load_settings, load_settings_file


def test_defaults_are_documented_with_units_where_physical():
    rows = describe(GatewaySettings)
    keys = {path for path, *_ in rows}
    assert {"imu.rate_hz", "gps.baud", "estimator.declination_deg"} <= keys
    assert all(doc for *_, doc in rows)
    units = {path: unit for path, _, unit, _ in rows}
    assert units["imu.rate_hz"] == "Hz"


def test_values_are_converted_to_the_declared_types():
    s = load_settings(GatewaySettings, {"imu": {"rate_hz": 480}, "estimator": {"method": "paper"}})
    assert s.imu.rate_hz == 480.0 and isinstance(s.imu.rate_hz, float)
    assert s.estimator.method == "paper"
    assert s.gps.baud == 9600  # untouched default


@pytest.mark.parametrize(
    ("table", "expected"),
    [
        ({"imu": {"bogus": 1}}, "imu.bogus: unknown key"),
        ({"imu": {"rate_hz": 1000}}, "imu.rate_hz: 1000.0 Hz is above the maximum 819.2 Hz"),
        ({"gps": {"baud": "fast"}}, "gps.baud: expected an integer"),
        ({"gps": {"baud": True}}, "gps.baud: expected an integer"),
        ({"estimator": {"method": "magic"}}, "estimator.method: expected one of"),
        ({"imu": {"filter_taps": 3}}, "imu: filter_taps=3 is not a power of two"),
        ({"imu": {"mounting": ["+x", "+x", "+z"]}}, "must use each of x, y, z exactly once"),
        ({"imu": 5}, "imu: expected a table"),
    ],
)
def test_bad_values_name_the_key_and_the_reason(table, expected):
    with pytest.raises(ConfigError) as info:
        load_settings(GatewaySettings, table)
    assert expected in str(info.value)


def test_all_errors_are_reported_at_once():
    with pytest.raises(ConfigError) as info:
        load_settings(GatewaySettings, {"imu": {"rate_hz": -1, "x": 1}, "gps": {"baud": 1.5}})
    assert len(info.value.errors) == 3


def test_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[imu\nrate_hz = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_settings_file(GatewaySettings, bad)
    with pytest.raises(ConfigError, match="no such file"):
        load_settings_file(GatewaySettings, tmp_path / "missing.toml")
    good = tmp_path / "good.toml"
    good.write_text('[vehicle]\nid = "van-7"\n[imu]\nmounting = ["-y", "+x", "+z"]\n')
    s = load_settings_file(GatewaySettings, good)
    assert s.vehicle.id == "van-7" and s.imu.mounting == ["-y", "+x", "+z"]
