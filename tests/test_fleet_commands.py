"""Live tracking asked from the fleet API reaches the car as a retained command on its own
topic (a real mosquitto, the real fleet app), the car applies and acknowledges it, and the
fleet records the acknowledgement."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.settings import FleetSettings
from gyrogate.uplink.mqtt import MqttPublisher
from gyrogate.uplink.settings import MqttSettings

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_broker import running_broker
from _fleet_server import operator_headers, running_server


def post(url: str, body: dict, headers: dict) -> tuple[int, dict]:
    req = urllib.request.Request(
        url, json.dumps(body).encode(), {**headers, "Content-Type": "application/json"}
    )
    try:
        with urllib.request.urlopen(req, timeout=15) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"{}")


def get(url: str, headers: dict):
    with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=15) as r:
        return json.loads(r.read())


@pytest.mark.slow
def test_live_tracking_from_the_api_to_the_car_and_its_acknowledgement(tmp_path):
    db = FleetDB.open(str(tmp_path / "fleet.db"))
    with running_broker() as broker:
        if broker.kind != "mosquitto":
            pytest.skip("needs mosquitto (MQTT v5 retained messages with expiry)")
        settings = dataclasses.replace(FleetSettings(), mqtt=broker.address)
        admin = operator_headers(db, "boss", "admin")
        reader = operator_headers(db, "viewer", "read-only")
        with running_server(db, settings) as url:
            api = f"{url}/api/v1/vehicles/car-001"
            assert post(f"{api}/live-tracking", {"minutes": 5}, reader)[0] == 403
            assert post(f"{api}/live-tracking", {"minutes": 0}, admin)[0] == 422
            assert post(f"{api}/live-tracking", {"minutes": "5"}, admin)[0] == 422
            status, cmd = post(f"{api}/live-tracking", {"minutes": 5}, admin)
            assert status == 202, cmd
            assert cmd["vehicle"] == "car-001" and cmd["until_unix_s"] > time.time() + 290
            # The car connects only now: the retained command is waiting for it.
            lives: list[float] = []

            async def car() -> dict:
                pub = MqttPublisher("car-001", MqttSettings(host=broker.host, port=broker.port))
                pub.commands.on_live_tracking = lives.append
                task = asyncio.ensure_future(pub.run())
                try:
                    deadline = time.monotonic() + 10
                    while time.monotonic() < deadline:
                        rows = get(f"{api}/commands", admin)
                        if rows and rows[0]["acknowledged"]:
                            break
                        await asyncio.sleep(0.1)
                    return pub.status()
                finally:
                    task.cancel()
                    await asyncio.gather(task, return_exceptions=True)

            car_status = asyncio.run(car())
            rows = get(f"{api}/commands", admin)
    db.close()
    assert lives == [pytest.approx(cmd["until_unix_s"])]
    assert car_status["commands"]["accepted"] == 1
    assert rows[0]["id"] == cmd["id"] and rows[0]["operator"] == "boss"
    assert rows[0]["acknowledged"] and rows[0]["accepted"] is True
