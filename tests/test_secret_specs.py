"""Secret specs in the settings: checked at load, read once where settings become runtime
objects (UplinkService, the fleet worker), with errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from gyrogate.app.config import GatewaySettings
from gyrogate.fleet.settings import FleetSettings
from gyrogate.secrets import SecretError, resolve_spec
from gyrogate.settings import ConfigError, load_settings
from gyrogate.uplink.service import resolve_secrets
from gyrogate.uplink.settings import HttpSettings, MqttSettings, UplinkSettings


def test_every_documented_secret_key_refuses_a_bare_value() -> None:
    for table in (
        {"uplink": {"mqtt": {"password": "pw"}}},
        {"uplink": {"modem": {"password": "pw"}}},
        {"uplink": {"http": {"token": "car.abc"}}},
        {"fleet": {"mqtt_password": "pw"}},
    ):
        with pytest.raises(ConfigError) as err:
            load_settings(GatewaySettings, table)
        (section,) = table
        ((key, value),) = table[section].items()
        name = f"{section}.{key}" + (f".{next(iter(value))}" if isinstance(value, dict) else "")
        assert f"{name} holds a value, not a secret spec" in str(err.value)
        assert 'pw"' not in str(err.value) and "car.abc" not in str(err.value)
    ok = load_settings(
        GatewaySettings,
        {"uplink": {"mqtt": {"password": "credential:mqtt-password"}, "http": {"token": ""}}},
    )
    assert ok.uplink.mqtt.password == "credential:mqtt-password"


def test_uplink_specs_resolve_to_their_secrets(tmp_path: Path) -> None:
    (tmp_path / "mqtt-password").write_text("s3cret-mqtt\n")
    token = tmp_path / "token"
    token.write_text("car-001.tokentokentoken")
    token.chmod(0o600)
    s = UplinkSettings(
        mqtt=MqttSettings(password="credential:mqtt-password"),
        http=HttpSettings(token=f"file:{token}"),
    )
    r = resolve_secrets(s, environ={"CREDENTIALS_DIRECTORY": str(tmp_path)})
    assert r.mqtt.password == "s3cret-mqtt"
    assert r.http.token == "car-001.tokentokentoken"
    assert r.modem.password == ""  # empty spec: none
    token.chmod(0o640)
    with pytest.raises(SecretError, match=r"^uplink\.http\.token: .*mode 0640"):
        resolve_secrets(s, environ={"CREDENTIALS_DIRECTORY": str(tmp_path)})


def test_the_fleet_worker_reads_its_broker_password_spec(tmp_path: Path) -> None:
    from gyrogate.fleet.service import run_worker

    loose = tmp_path / "pw"
    loose.write_text("pw")
    loose.chmod(0o644)
    settings = FleetSettings(db_url=str(tmp_path / "f.db"), mqtt_password=f"file:{loose}")
    with pytest.raises(SecretError, match=r"^fleet\.mqtt_password: .*mode 0644"):
        run_worker(settings, "w-0")
    with pytest.raises(SecretError, match=r"fleet\.mqtt_password holds a value"):
        resolve_spec("fleet.mqtt_password", "plain")
