"""The event data recorder's upload over HTTP, car and fleet both real: a window frozen by the
real EdrRecorder goes from an HTTP-only car (UplinkService: HTTP publisher, pump) to the
fleet app served by uvicorn (SQLite) as `POST /api/v1/edr`, one CBOR message a request; the
fleet stores it bit for bit, the `edr_ack` comes back in an ingest answer, the car frees the
window and its acknowledgement is recorded. An answer lost on the way back makes the car
send the part again, stored once. Bad messages are refused with the MQTT path's reasons."""

from __future__ import annotations

import asyncio
import dataclasses
import sys
import threading
import time
from pathlib import Path

import cbor2
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from gyrogate.bench.edr_uplink import frozen_window
from gyrogate.bench.uplink_rig import Subscriber
from gyrogate.edr_wire import SUMMARY_FORMAT, summary_message
from gyrogate.fleet.app import create_app
from gyrogate.fleet.command_store import (
    pending_commands,
    record_command,
    record_edr_ack,
    vehicle_commands,
)
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.edr import EdrFleetStore, fleet_edr_block, fleet_edr_chunk
from gyrogate.storage import BlockStore
from gyrogate.storage.edr import EdrSettings
from gyrogate.storage.edr_upload import EdrUploadQueue
from gyrogate.uplink.service import UplinkService

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_records import OLD_COMMANDS_TABLE_DDL
from test_edr_upload import _single_thread
from test_fleet_db import db  # noqa: F401
from test_uplink_http_fleet import LossyProxy, car_settings, fleet_server
from test_uplink_mqtt import until

TIMEOUT_S = 90.0  # generous: the machine is shared and its clock can stall
BLOCKS_PER_CHUNK = 2


def _count(fleet: FleetDB, table, vehicle: str, edr_id: int) -> int:
    c = table.c
    with fleet.engine.connect() as conn:
        q = select(func.count()).where(c.vehicle == vehicle, c.edr_id == edr_id)
        return int(conn.execute(q).scalar_one())


def test_an_http_car_uploads_a_window_bit_exact_gets_its_ack_and_frees_it(tmp_path):
    settings = EdrSettings(pre_s=1.0, post_s=1.0, upload_blocks_per_chunk=BLOCKS_PER_CHUNK)
    edr, edr_id = frozen_window(tmp_path / "gw.db.edr.sqlite", settings)
    upload = EdrUploadQueue.open(edr)
    outbox = BlockStore.open(tmp_path / "gw.db")
    chunks = -(-edr.block_count(edr_id) // BLOCKS_PER_CHUNK)
    pool, in_storage = _single_thread()
    with fleet_server(tmp_path) as (fleet, base, token):
        host, port = base.rpartition("//")[2].split(":")
        # the answer to the first chunk is lost: the fleet has it, the car never heard
        proxy = LossyProxy((host, int(port)), drop=b"edr_chunk")
        car = car_settings(f"http://127.0.0.1:{proxy.port}", token)
        car = dataclasses.replace(car, pump=dataclasses.replace(car.pump, edr_poll_s=0.05))
        fleet_store = EdrFleetStore(fleet.engine)

        def car_acked() -> bool:
            win = fleet_store.window("car-001", edr_id)
            return win is not None and win["car_acked_unix_s"] is not None

        async def main() -> tuple[dict, dict]:
            async with UplinkService(
                outbox, car, "car-001", edr=upload, in_storage=in_storage
            ) as up:
                done = await until(
                    lambda: up.publisher.commands.edr_acks == 1 and car_acked(), TIMEOUT_S
                )
                assert done, (up.pump.status() if up.pump else None, up.publisher.status())
                assert await until(lambda: up.publisher.status()["acks_pending"] == 0, TIMEOUT_S)
                assert up.pump is not None
                pump = up.pump
                # The edr_ack comes in the last chunk's answer: the car may act on it before
                # the pump has counted that answer's chunk.
                assert await until(
                    lambda: pump.status()["edr"]["chunks_acked"] == chunks, TIMEOUT_S
                ), pump.status()
                return pump.status(), up.publisher.status()

        try:
            pump, publisher = asyncio.run(main())
        finally:
            proxy.close()
            pool.shutdown()
        win = fleet_store.window("car-001", edr_id)
        blocks = fleet_store.blocks("car-001", edr_id)
        stored_chunks = _count(fleet, fleet_edr_chunk, "car-001", edr_id)
        stored_blocks = _count(fleet, fleet_edr_block, "car-001", edr_id)
        with fleet.engine.connect() as conn:
            (cmd,) = conn.execute(select(vehicle_commands)).mappings().all()
        still_pending = pending_commands(fleet, "car-001", time.time())
    # the car: every part accepted once, the window acknowledged and free
    assert edr.window(edr_id).acknowledged
    assert pump["edr"]["summaries_acked"] == 1 and pump["edr"]["chunks_acked"] == chunks
    assert publisher["commands"]["edr_acks"] == 1 and publisher["commands"]["refused"] == {}
    assert publisher["acks_sent"] == 1
    # the relay: the summary first, the lost answer's chunk sent twice, nothing else twice
    assert proxy.dropped == 1
    edr_requests = [r for r in proxy.requests if r == b"/api/v1/edr"]
    assert len(edr_requests) == chunks + 2
    # the fleet: bit for bit, each part once, complete, acknowledged both ways
    assert blocks == edr.raw_blocks(edr_id, 0, 10_000)
    assert stored_chunks == chunks and stored_blocks == edr.block_count(edr_id)
    assert win is not None and win["complete"] and win["chunks_stored"] == chunks
    assert win["ack_sent_unix_s"] is not None and win["car_acked_unix_s"] is not None
    assert (cmd["id"], cmd["kind"], cmd["accepted"]) == (f"edr-{edr_id}", "edr_ack", True)
    assert still_pending == []
    upload.close()
    edr.close()
    outbox.close()


def test_the_edr_endpoint_refuses_bad_messages_with_the_mqtt_reasons(tmp_path):
    fleet = FleetDB.open(str(tmp_path / "fleet.db"))
    token = fleet.add_vehicle("car-001")
    other = fleet.add_vehicle("car-002")
    summary = summary_message(
        "car-001", 1, chunks=1, blocks=1, summary={"format": SUMMARY_FORMAT, "v": 1}
    )
    with TestClient(create_app(fleet)) as client:

        def post(body: bytes, tok: str | None = token):
            headers = {"Content-Type": "application/cbor"}
            if tok:
                headers["Authorization"] = f"Bearer {tok}"
            return client.post("/api/v1/edr", content=body, headers=headers)

        assert post(summary, None).status_code == 401
        assert post(b"\xff\x00not cbor").status_code == 400
        wrong = post(summary, other)  # car-002's token, car-001's message
        assert wrong.status_code == 422
        assert wrong.json()["rejected"][0]["reason"] == "edr_wrong_vehicle"
        assert post(cbor2.dumps({"v": 3})).status_code == 422
        ok = post(summary)
        assert ok.status_code == 200 and ok.json() == {"stored": True, "complete": False}
        again = post(summary)  # already there: stored once, still "stored"
        assert again.status_code == 200 and again.json()["stored"] is True
        assert client.app.state.rejects.totals == {
            "edr_bad_cbor": 1,
            "edr_wrong_vehicle": 1,
            "edr_bad_version": 1,
        }
    win = EdrFleetStore(fleet.engine).window("car-001", 1)
    assert win is not None and win["chunks_stored"] == 0 and not win["complete"]
    fleet.close()


def test_two_vehicles_each_have_their_own_edr_ack_of_window_1(tmp_path):
    fleet = FleetDB.open(str(tmp_path / "fleet.db"))
    now = time.time()
    a = record_edr_ack(fleet, "car-001", 1, now)
    b = record_edr_ack(fleet, "car-002", 1, now)
    record_edr_ack(fleet, "car-001", 1, now + 1)  # the window completed again: once
    assert pending_commands(fleet, "car-001", now) == [a]
    assert pending_commands(fleet, "car-002", now) == [b]
    assert a == {"v": 1, "id": "edr-1", "vehicle": "car-001", "kind": "edr_ack", "edr_id": 1}
    fleet.close()


def test_a_commands_table_keyed_by_id_alone_is_rebuilt_with_its_rows(db):  # noqa: F811
    # what earlier versions created: the key is the id alone
    with db.engine.begin() as conn:
        conn.exec_driver_sql("DROP TABLE vehicle_commands")  # FleetDB.open made today's
        conn.exec_driver_sql(OLD_COMMANDS_TABLE_DDL)
        conn.exec_driver_sql(
            "CREATE INDEX ix_vehicle_commands_vehicle ON vehicle_commands (vehicle)"
        )
    now = time.time()
    with db.engine.begin() as conn:
        conn.exec_driver_sql(
            "INSERT INTO vehicle_commands (id, vehicle, kind, until_unix_s, issued_at, operator)"
            f" VALUES ('old-1', 'car-001', 'live_tracking', {now + 600}, "
            "'2026-01-01 00:00:00', 'boss')"
        )
    record_edr_ack(db, "car-001", 1, now)
    record_edr_ack(db, "car-002", 1, now)
    live = record_command(db, "car-002", 5, "boss", now)
    assert [c["id"] for c in pending_commands(db, "car-001", now)] == ["edr-1", "old-1"]
    assert {c["id"] for c in pending_commands(db, "car-002", now)} == {live["id"], "edr-1"}


def _retained(broker, topic_filter: str) -> list[tuple[str, bytes]]:
    """The retained messages on topic_filter now: a fresh subscriber's, up to a marker it
    publishes after its subscription (the broker sends the retained ones before it)."""
    import paho.mqtt.client as mqtt

    got: list[tuple[str, bytes]] = []
    marker = f"gyrogate-test/marker/{time.monotonic_ns()}"
    done = threading.Event()
    subscribed = threading.Event()

    def on_message(_c, _u, msg):
        if msg.topic == marker:
            done.set()
        elif msg.retain:
            got.append((msg.topic, msg.payload))

    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
    client.on_message = on_message
    client.on_subscribe = lambda *a: subscribed.set()
    client.connect(broker.host, broker.port)
    client.loop_start()
    try:
        client.subscribe([(topic_filter, 1), (marker, 1)])
        assert subscribed.wait(TIMEOUT_S)
        client.publish(marker, b"x", qos=1)
        assert done.wait(TIMEOUT_S)
    finally:
        client.loop_stop()
        client.disconnect()
    return got


def test_a_window_answered_over_http_leaves_no_retained_edr_ack_on_the_broker(tmp_path):
    """With a broker configured, the fleet publishes the edr_ack of a window made whole over
    HTTP retained (for a car back on MQTT); the car's answer over HTTP clears it."""
    from _fleet_broker import running_broker
    from _fleet_server import running_server

    from gyrogate.fleet.settings import FleetSettings

    settings = EdrSettings(pre_s=1.0, post_s=1.0, upload_blocks_per_chunk=BLOCKS_PER_CHUNK)
    edr, edr_id = frozen_window(tmp_path / "gw.db.edr.sqlite", settings)
    upload = EdrUploadQueue.open(edr)
    outbox = BlockStore.open(tmp_path / "gw.db")
    pool, in_storage = _single_thread()
    fleet = FleetDB.open(str(tmp_path / "fleet.db"))
    token = fleet.add_vehicle("car-001")
    topic = f"gyrogate/v1/car-001/cmd/edr-ack/{edr_id}"
    with running_broker() as broker:
        fleet_settings = dataclasses.replace(FleetSettings(), mqtt=broker.address)
        watcher = Subscriber(broker.host, broker.port, topic=topic)

        def seen() -> list[bytes]:
            return [payload for _, _, payload in watcher.messages]

        try:
            with running_server(fleet, fleet_settings) as base:
                car = car_settings(base, token)
                car = dataclasses.replace(car, pump=dataclasses.replace(car.pump, edr_poll_s=0.05))
                fleet_store = EdrFleetStore(fleet.engine)

                def car_acked() -> bool:
                    win = fleet_store.window("car-001", edr_id)
                    return win is not None and win["car_acked_unix_s"] is not None

                async def main() -> None:
                    async with UplinkService(
                        outbox, car, "car-001", edr=upload, in_storage=in_storage
                    ) as up:
                        assert await until(
                            lambda: up.publisher.commands.edr_acks == 1 and car_acked(), TIMEOUT_S
                        ), up.publisher.status()
                        # the clearing follows the answer's record in the same request
                        assert await until(lambda: b"" in seen(), TIMEOUT_S), seen()

                asyncio.run(main())
                retained = _retained(broker, "gyrogate/v1/car-001/cmd/#")
        finally:
            watcher.close()
            pool.shutdown()
    # published for the window, then cleared: nothing retained is left for the car
    assert any(p and b'"edr_ack"' in p for p in seen()), seen()
    assert retained == []
    assert edr.window(edr_id).acknowledged
    upload.close()
    edr.close()
    outbox.close()
