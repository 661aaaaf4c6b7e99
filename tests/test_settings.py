import pytest

from gyrogate.app.config import GatewaySettings
from gyrogate.settings import (
    ConfigError,
    apply_live,
    describe,
    load_settings,
    load_settings_file,
    secret_paths,
)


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


def _float_keys(cls) -> list[str]:
    import dataclasses
    import typing

    keys = []
    for path, default, *_ in describe(cls):
        if isinstance(default, float):
            keys.append(path)
    # optional floats (unset by default) too
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            keys += [f"{f.name}.{k}" for k in _optional_float_keys(hints[f.name])]
    return sorted(set(keys))


def _optional_float_keys(cls) -> list[str]:
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += [f"{f.name}.{k}" for k in _optional_float_keys(tp)]
        elif float in typing.get_args(tp):
            out.append(f.name)
    return out


def _table(path: str, value) -> dict:
    table: dict = {}
    node = table
    *parents, leaf = path.split(".")
    for part in parents:
        node = node.setdefault(part, {})
    node[leaf] = value
    return table


def test_nan_is_refused_for_every_float_setting():
    keys = _float_keys(GatewaySettings)
    assert {"imu.rate_hz", "daemon.status_interval_s", "estimator.declination_deg"} <= set(keys)
    for key in keys:
        with pytest.raises(ConfigError) as info:
            load_settings(GatewaySettings, _table(key, float("nan")))
        assert f"{key}: NaN is not allowed" in str(info.value), key


def test_a_field_may_allow_nan_explicitly():
    from dataclasses import dataclass

    from gyrogate.settings import setting

    @dataclass(frozen=True)
    class S:
        offset: float = setting(0.0, doc="an offset; NaN: none", allow_nan=True)

    import math

    assert math.isnan(load_settings(S, {"offset": float("nan")}).offset)


def test_baud_rates_are_those_of_the_uart():
    with pytest.raises(ConfigError) as info:
        load_settings(GatewaySettings, {"gps": {"baud": 9601}, "uplink": {"modem": {"baud": 7}}})
    assert "gps.baud: 9601 baud is not one of 4800, 9600" in str(info.value)
    assert "uplink.modem.baud: 7 baud is not one of" in str(info.value)
    assert load_settings(GatewaySettings, {"gps": {"baud": 38400}}).gps.baud == 38400


@pytest.mark.parametrize(
    ("url", "ok"),
    [
        ("mysql://x", False),
        ("oracle://u@h/d", False),
        ("", False),
        ("sqlite+aiosqlite:///f.db", False),
        ("fleet.db", True),
        ("sqlite:///var/lib/f.db", True),
        ("postgresql+psycopg://fleet@db/fleet", True),
    ],
)
def test_the_fleet_database_is_one_storage_can_open(url, ok):
    table = {"fleet": {"db_url": url}}
    if ok:
        assert load_settings(GatewaySettings, table).fleet.db_url == url
    else:
        with pytest.raises(ConfigError, match=r"fleet\.db_url: "):
            load_settings(GatewaySettings, table)


def test_a_bad_vehicle_id_is_refused_by_the_shared_rule():
    for bad in ("car 001!", "car/1", "#", "", "x" * 65):
        with pytest.raises(ConfigError, match=r"vehicle\.id: "):
            load_settings(GatewaySettings, {"vehicle": {"id": bad}})
    assert load_settings(GatewaySettings, {"vehicle": {"id": "van_7.b-2"}}).vehicle.id


def test_a_section_after_a_bad_one_is_still_checked_whole():
    # gps fails on a field, imu (after it) on its own cross-field rule: both are reported.
    with pytest.raises(ConfigError) as info:
        load_settings(GatewaySettings, {"gps": {"rate_hz": 99.0}, "imu": {"filter_taps": 3}})
    assert len(info.value.errors) == 2
    assert "filter_taps=3 is not a power of two" in str(info.value)


def test_the_secret_fields_are_the_ones_their_sections_mark():
    assert secret_paths(GatewaySettings()) == [
        "uplink.modem.password",
        "uplink.mqtt.password",
        "uplink.http.token",
        "fleet.mqtt_password",
    ]


def test_a_reload_takes_the_live_fields_and_lists_the_others():
    old = GatewaySettings()
    new = load_settings(
        GatewaySettings,
        {
            "log": {"level": "debug"},
            "daemon": {"heading_interval_s": 2.0, "realtime_priority": 5},
            "imu": {"rate_hz": 100.0},
        },
    )
    running, restart = apply_live(old, new)
    assert running.log.level == "debug" and running.daemon.heading_interval_s == 2.0
    assert running.daemon.realtime_priority == old.daemon.realtime_priority
    assert running.imu == old.imu
    assert restart == ["imu.rate_hz", "daemon.realtime_priority"]
    assert apply_live(old, old) == (old, [])
