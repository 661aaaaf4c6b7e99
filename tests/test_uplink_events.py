"""Driving events as priority records: the uplink's pump sends the event outbox before the
routine heading records, over a real mosquitto, on `gyrogate/v1/<vehicle>/event` (QoS 1),
into the real fleet MQTT ingest (SQLite) and its API; a sent event leaves the outbox once
acknowledged, one the fleet's rules refuse is parked and never sent."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import time

from fastapi.testclient import TestClient

from gyrogate.bench.uplink_rig import Subscriber, make_record, rig_settings
from gyrogate.fleet.app import create_app
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.events import EventStore
from gyrogate.fleet.mqtt_ingest import MqttIngestWorker
from gyrogate.fleet.settings import FleetSettings
from gyrogate.storage import BlockStore
from gyrogate.storage.event_outbox import EventOutbox
from gyrogate.uplink.service import UplinkService
from tests._broker import mqtt_broker  # noqa: F401
from tests._fleet_server import operator_headers
from tests.test_uplink_mqtt import until

ROUTINE_RECORDS = 500


def _event(kind: str, peak_g: float, t_unix_s: float) -> dict:
    return {
        "kind": kind,
        "start_s": t_unix_s,
        "end_s": t_unix_s + 0.08,
        "peak_g": peak_g,
        "delta_v_mps": 2.5,
        "speed_before_mps": 16.7,
        "speed_after_mps": 15.9,
        "heading_deg": 271.5,
        "lat_deg": 42.6974,
        "lon_deg": 23.3249,
        "saturated": False,
        "gps_checked": True,
    }


def test_an_event_behind_500_records_arrives_first_and_a_refused_one_is_parked(
    tmp_path,
    mqtt_broker,  # noqa: F811
) -> None:
    store = BlockStore.open(tmp_path / "gyrogate.db")
    t0 = time.time() - 600.0
    for i in range(ROUTINE_RECORDS):
        store.add_heading_record(make_record(i, t_unix_s=t0 + i))
    events = EventOutbox.open(tmp_path / "gyrogate.db.edr.sqlite")
    events.add("car-001", _event("braking", 500.0, t0 + 10.0))  # beyond any car: refused
    impact = events.add("car-001", _event("impact", 5.0, t0 + 20.0), edr_id=1)
    settings = dataclasses.replace(
        rig_settings(mqtt_broker.host, mqtt_broker.port), transport="direct"
    )
    sub = Subscriber(mqtt_broker.host, mqtt_broker.port, topic="gyrogate/v1/car-001/+")
    fleet = FleetDB.open(str(tmp_path / "fleet.db"))
    fleet.register_vehicles(["car-001"])
    fleet_settings = dataclasses.replace(
        FleetSettings(), mqtt=f"{mqtt_broker.host}:{mqtt_broker.port}", group="ev"
    )
    worker = MqttIngestWorker(fleet, fleet_settings, "ev-worker")
    worker.start()
    assert worker.subscribed.wait(10)

    async def main() -> dict:
        async with UplinkService(store, settings, "car-001", events=events) as up:
            assert await until(lambda: store.outbox_count() == 0, 60.0)
            return up.pump.status()

    try:
        pump = asyncio.run(main())
        fleet_events = EventStore(fleet.engine)
        deadline = time.monotonic() + 30.0
        while not fleet_events.events("car-001") and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sub.client.loop_stop()
        sub.client.disconnect()
        worker.stop()
    topics = [topic for _, topic, _ in sub.messages]
    assert topics[0] == "gyrogate/v1/car-001/event"
    assert topics.count("gyrogate/v1/car-001/event") == 1
    (msg,) = json.loads(sub.messages[0][2])
    assert msg["kind"] == "impact" and msg["seq"] == impact and msg["edr_id"] == 1
    assert pump["events_sent"] == 1 and pump["events_acked"] == 1
    # the refused event: parked with its reason, still in the file, no longer offered
    assert events.count() == 1 and events.count(include_parked=False) == 0
    assert events.next_batch("car-001") == ([], b"[]")
    events.close()
    store.close()
    # the fleet stored it once, with its window's id, and shows it in the API
    (row,) = fleet_events.events("car-001")
    assert row["seq"] == impact and row["kind"] == "impact" and row["edr_id"] == 1
    assert row["peak_g"] == 5.0 and row["lat_deg"] == 42.6974
    app = create_app(fleet, fleet_settings)
    with TestClient(app) as client:
        assert client.get("/api/v1/vehicles/car-001/events").status_code == 401
    with TestClient(app, headers=operator_headers(fleet)) as client:
        (api,) = client.get("/api/v1/vehicles/car-001/events").json()
    assert api["seq"] == impact and api["t_unix_s"] == row["t_unix_s"]
    fleet.close()
