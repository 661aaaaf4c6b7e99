"""The event data recorder's upload end to end: a window frozen by the real EdrRecorder goes
car -> mosquitto -> fleet ingest worker (SQLite) as its summary then raw chunks, is
reassembled bit for bit, acknowledged back with the `edr_ack` command, and the car frees it;
a restart resumes where the broker's acknowledgements stopped; bad messages are refused and
counted without holding up the ones behind them; an ack for a window the car does not hold
is refused and counted on the car."""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import json
import time

import cbor2
import paho.mqtt.client as mqtt
import pytest
from fastapi.testclient import TestClient
from paho.mqtt.enums import CallbackAPIVersion

from gyrogate.bench.edr_uplink import frozen_window
from gyrogate.bench.uplink_rig import Subscriber, rig_settings
from gyrogate.edr_wire import EdrWireError, chunk_message, parse_message, summary_message
from gyrogate.fleet.app import create_app
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.edr import EdrFleetStore
from gyrogate.fleet.mqtt_ingest import MqttIngestWorker
from gyrogate.fleet.settings import FleetSettings
from gyrogate.storage import BlockStore
from gyrogate.storage.edr import EdrSettings, EdrStore
from gyrogate.storage.edr_upload import SUMMARY_PART, EdrUploadQueue
from gyrogate.uplink.service import UplinkService
from tests._broker import mqtt_broker  # noqa: F401
from tests._fleet_server import operator_headers
from tests.test_fleet_db import db  # noqa: F401
from tests.test_uplink_mqtt import until

AXES = ["+x", "+y", "+z"]
BLOCKS_PER_CHUNK = 2


def _window(tmp_path, *, post_s: float = 1.0) -> tuple[EdrStore, int]:
    """A window made by the real recorder over the emulator's blocks, its jobs run at once:
    1 s before a forced trigger, `post_s` after it."""
    settings = EdrSettings(pre_s=1.0, post_s=post_s, upload_blocks_per_chunk=BLOCKS_PER_CHUNK)
    store, edr_id = frozen_window(tmp_path / "gyrogate.db.edr.sqlite", settings)
    assert store.window(edr_id).state == "complete"
    return store, edr_id


def _single_thread():
    """The daemon's rule, kept here: every statement on the files runs on one thread."""
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="storage")

    def in_storage(fn, *args):
        return asyncio.get_running_loop().run_in_executor(pool, fn, *args)

    return pool, in_storage


def _fleet(tmp_path, broker, vehicle: str, group: str):
    fleet = FleetDB.open(str(tmp_path / "fleet.db"))
    fleet.register_vehicles([vehicle])
    settings = dataclasses.replace(
        FleetSettings(), mqtt=f"{broker.host}:{broker.port}", group=group
    )
    worker = MqttIngestWorker(fleet, settings, f"{group}-worker")
    worker.start()
    assert worker.subscribed.wait(10)
    return fleet, settings, worker


def _stop(sub, worker, pool) -> None:
    sub.client.loop_stop()
    sub.client.disconnect()
    if worker is not None:
        worker.stop()
    pool.shutdown()


def _chunks(store, edr_id) -> int:
    return -(-store.block_count(edr_id) // BLOCKS_PER_CHUNK)


def _car_settings(broker):
    s = rig_settings(broker.host, broker.port, edr_poll_s=0.05)
    return dataclasses.replace(s, transport="direct")


def _publish(broker, topic: str, payload: bytes, *, retain: bool = False) -> None:
    c = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
    c.connect(broker.host, broker.port)
    c.loop_start()
    c.publish(topic, payload, qos=1, retain=retain).wait_for_publish(10)
    c.disconnect()
    c.loop_stop()


def test_messages_round_trip_and_bad_ones_are_refused_with_their_reason(tmp_path):
    store, edr_id = _window(tmp_path)
    raw = store.raw_blocks(edr_id, 0, 2)
    msg = chunk_message("car-001", edr_id, 1, 3, 300, AXES, raw)
    got = parse_message(msg, "car-001")
    assert got["blocks"] == raw and got["chunk"] == 1 and got["mounting"] == AXES
    summary = summary_message("car-001", edr_id, 3, 6, store.summary(edr_id))
    assert parse_message(summary, "car-001")["summary"]["edr_id"] == edr_id
    n, phase, frames, crc, words, t_s = raw[0]
    flipped = bytes([words[0] ^ 1]) + words[1:]
    bad = {
        "bad_cbor": b"\xff\x00garbage",
        "wrong_vehicle": msg,
        "out_of_range": chunk_message("car-001", edr_id, 3, 3, 300, AXES, raw),
        "bad_block": chunk_message(
            "car-001", edr_id, 0, 3, 300, AXES, [(n, phase, frames, crc, flipped, t_s)]
        ),
        "bad_version": cbor2.dumps({**cbor2.loads(msg), "v": 3}),
        "bad_message": cbor2.dumps([1, 2, 3]),
    }
    for reason, payload in bad.items():
        with pytest.raises(EdrWireError) as err:
            parse_message(payload, "car-002" if reason == "wrong_vehicle" else "car-001")
        assert err.value.reason == reason
    store.close()


def test_the_queue_resumes_keeps_its_chunking_and_sends_again_when_never_acknowledged(
    tmp_path, monkeypatch
):
    from gyrogate.storage import edr_upload

    store, edr_id = _window(tmp_path)
    chunks = _chunks(store, edr_id)
    upload = EdrUploadQueue.open(store)
    assert upload.next_message("car-001")[:2] == (edr_id, SUMMARY_PART)
    upload.accepted(edr_id, SUMMARY_PART)
    for c in range(2):
        assert upload.next_message("car-001")[:2] == (edr_id, c)
        upload.accepted(edr_id, c)
    upload.close()
    # reopened with another chunking: the window keeps the one its upload began with
    upload = EdrUploadQueue.open(store, blocks_per_chunk=7)
    edr, part, payload = upload.next_message("car-001")
    assert (edr, part) == (edr_id, 2)
    assert len(parse_message(payload, "car-001")["blocks"]) == BLOCKS_PER_CHUNK
    assert upload.progress() == {"windows_pending": 1, "windows_awaiting_ack": 0,
                                 "chunks_sent": 2, "chunks_total": chunks,
                                 "blocks_corrupt": 0}  # fmt: skip
    for c in range(2, chunks):
        upload.accepted(edr_id, c)
    now = time.time()
    monkeypatch.setattr(edr_upload.time, "time", lambda: now)
    assert upload.next_message("car-001") is None  # all on the broker: the fleet's turn
    assert upload.progress()["windows_awaiting_ack"] == 1
    # no acknowledgement for longer than upload_resend_after_s: the window goes again
    monkeypatch.setattr(edr_upload.time, "time", lambda: now + 6 * 3600.0 + 1)
    assert upload.next_message("car-001")[:2] == (edr_id, SUMMARY_PART)
    assert upload.acknowledge(12345) == "unknown"
    assert upload.acknowledge(edr_id) == "acknowledged" and store.window(edr_id).acknowledged
    assert upload.acknowledge(edr_id) == "already"
    assert upload.next_message("car-001") is None and upload.progress()["windows_pending"] == 0
    upload.close()
    store.close()


def test_the_fleet_keeps_each_part_once_and_a_window_is_complete_with_its_last(
    tmp_path,
    db,  # noqa: F811
):
    """On SQLite and the real PostgreSQL (tests/test_fleet_db.py's fixture)."""
    store, edr_id = _window(tmp_path)
    upload = EdrUploadQueue.open(store)
    messages = []
    while (nxt := upload.next_message("car-001")) is not None:
        messages.append(parse_message(nxt[2], "car-001"))
        upload.accepted(edr_id, nxt[1])
    summary, chunks = messages[0], messages[1:]
    fleet = EdrFleetStore(db.engine)
    # chunks before the summary (two workers share the topic): stored, not complete yet
    assert fleet.store(chunks[:2] + chunks[:1]) == []
    assert fleet.store([summary, summary]) == []
    assert fleet.store(chunks[2:-1]) == []
    assert fleet.store([chunks[-1]]) == [("car-001", edr_id)]
    # a redelivered part of a complete window: stored once, acknowledged again
    assert fleet.store([chunks[0]]) == [("car-001", edr_id)]
    win = fleet.window("car-001", edr_id)
    assert win["complete"] and win["chunks_stored"] == len(chunks) == win["chunks"]
    assert fleet.blocks("car-001", edr_id) == store.raw_blocks(edr_id, 0, 10_000)
    assert win["summary"] == json.loads(json.dumps(store.summary(edr_id)))
    assert fleet.car_acked("car-001", edr_id) and not fleet.car_acked("car-001", 999)
    assert fleet.windows("car-001")[0]["car_acked_unix_s"] is not None
    assert fleet.windows("car-002") == [] and fleet.window("car-002", edr_id) is None
    upload.close()
    store.close()


def test_a_window_travels_to_the_fleet_bit_exact_and_its_ack_frees_it(
    tmp_path,
    mqtt_broker,  # noqa: F811
):
    if mqtt_broker.kind != "mosquitto":
        pytest.skip("needs mosquitto (MQTT v5: the fleet's retained command)")
    vehicle = "car-101"
    store, edr_id = _window(tmp_path)
    upload = EdrUploadQueue.open(store)
    outbox = BlockStore.open(tmp_path / "gyrogate.db")
    fleet, fleet_settings, worker = _fleet(tmp_path, mqtt_broker, vehicle, "edr1")
    sub = Subscriber(mqtt_broker.host, mqtt_broker.port, topic=f"gyrogate/v1/{vehicle}/#")
    pool, in_storage = _single_thread()

    async def main():
        async with UplinkService(
            outbox, _car_settings(mqtt_broker), vehicle, edr=upload, in_storage=in_storage
        ) as up:
            acked = await until(
                lambda: up.publisher.commands.edr_acks == 1 and worker.edr_acks_answered == 1,
                60.0,
            )
            assert acked, (up.pump.status(), worker.stats)
            # an acknowledgement for a window this car never had: refused, counted
            _publish(
                mqtt_broker,
                f"gyrogate/v1/{vehicle}/cmd/edr-ack/999",
                json.dumps(
                    {"v": 1, "id": "edr-999", "vehicle": vehicle, "kind": "edr_ack", "edr_id": 999}
                ).encode(),
                retain=True,
            )
            assert await until(lambda: up.publisher.commands.refused.get("unknown_edr") == 1, 30.0)
            await asyncio.sleep(0.3)  # its answer is published
            return up.pump.status(), up.publisher.status()

    try:
        pump, publisher = asyncio.run(main())
    finally:
        _stop(sub, worker, pool)
    # the car: the window is acknowledged, free for the recorder's retention
    assert store.window(edr_id).acknowledged
    assert pump["edr"]["summaries_acked"] == 1
    chunks = _chunks(store, edr_id)
    assert pump["edr"]["chunks_acked"] == chunks
    assert publisher["commands"]["refused"] == {"unknown_edr": 1}
    # the summary was the first of the window's messages on the broker
    edr_msgs = [cbor2.loads(p) for _, t, p in sub.messages if t.endswith("/edr")]
    assert edr_msgs[0]["type"] == "edr_summary" and len(edr_msgs) == chunks + 1
    answers = [json.loads(p) for _, t, p in sub.messages if t.endswith("/ack")]
    assert {(a["id"], a["accepted"], a["reason"]) for a in answers} == {
        (f"edr-{edr_id}", True, None),
        ("edr-999", False, "unknown_edr"),
    }
    # the fleet: every block bit for bit, complete, acknowledged, the car's answer recorded
    fleet_store = EdrFleetStore(fleet.engine)
    assert fleet_store.blocks(vehicle, edr_id) == store.raw_blocks(edr_id, 0, 10_000)
    win = fleet_store.window(vehicle, edr_id)
    assert win["complete"] and win["chunks_stored"] == chunks
    assert win["ack_sent_unix_s"] is not None and win["car_acked_unix_s"] is not None
    app = create_app(fleet, fleet_settings)
    with TestClient(app) as client:
        assert client.get(f"/api/v1/vehicles/{vehicle}/edr").status_code == 401
        assert client.get(f"/api/v1/vehicles/{vehicle}/edr/{edr_id}").status_code == 401
    with TestClient(app, headers=operator_headers(fleet)) as client:
        (listed,) = client.get(f"/api/v1/vehicles/{vehicle}/edr").json()
        one = client.get(f"/api/v1/vehicles/{vehicle}/edr/{edr_id}").json()
        assert client.get(f"/api/v1/vehicles/{vehicle}/edr/77").status_code == 404
        assert client.get(f"/api/v1/vehicles/{vehicle}/edr/{2**64}").status_code == 422
    summary = store.summary(edr_id)
    assert listed["edr_id"] == edr_id and listed["complete"] and "delta_v" not in listed["summary"]
    assert listed["max_delta_v_mps"] == summary["max_delta_v"]["resultant_mps"]
    assert one["complete"] and one["summary"]["delta_v"] == summary["delta_v"]
    upload.close()
    store.close()
    outbox.close()
    fleet.close()


class _IgnitionOff(EdrUploadQueue):
    """The car is switched off once `parts` parts were accepted: nothing more is offered."""

    parts = 4

    def next_message(self, vehicle):
        per = self.window_progress()
        done = sum(p["chunks_sent"] + p["summary_sent"] for p in per.values())
        return None if done >= self.parts else super().next_message(vehicle)


def test_a_restart_mid_upload_resumes_and_bad_messages_do_not_block_the_window(
    tmp_path,
    mqtt_broker,  # noqa: F811
):
    if mqtt_broker.kind != "mosquitto":
        pytest.skip("needs mosquitto (MQTT v5: the fleet's retained command)")
    vehicle = "car-102"
    store, edr_id = _window(tmp_path, post_s=2.0)
    outbox = BlockStore.open(tmp_path / "gyrogate.db")
    fleet, _, worker = _fleet(tmp_path, mqtt_broker, vehicle, "edr2")
    sub = Subscriber(mqtt_broker.host, mqtt_broker.port, topic=f"gyrogate/v1/{vehicle}/edr")
    pool, in_storage = _single_thread()
    chunks = _chunks(store, edr_id)
    assert chunks >= 6

    async def first_run():
        upload = await in_storage(_IgnitionOff.open, store)
        async with UplinkService(
            outbox, _car_settings(mqtt_broker), vehicle, edr=upload, in_storage=in_storage
        ) as up:
            assert await until(lambda: up.pump.stats.edr_chunks_acked >= 3, 60.0)
            await asyncio.sleep(0.3)  # nothing more comes
        progress = await in_storage(upload.window_progress)
        await in_storage(upload.close)
        return progress[edr_id]

    async def second_run():
        upload = await in_storage(EdrUploadQueue.open, store)
        async with UplinkService(
            outbox, _car_settings(mqtt_broker), vehicle, edr=upload, in_storage=in_storage
        ) as up:
            assert await until(lambda: up.publisher.commands.edr_acks == 1, 60.0)
            status = up.pump.status()
        await in_storage(upload.close)
        return status

    try:
        before = asyncio.run(first_run())
        assert before == {
            "summary_sent": True, "chunks_sent": 3, "chunks": chunks, "blocks_corrupt": 0
        }  # fmt: skip
        # the fleet has the summary and three chunks: not complete, nothing acknowledged
        assert asyncio.run(asyncio.wait_for(_wait_chunks(fleet, vehicle, edr_id, 3), 30))
        assert not store.window(edr_id).acknowledged
        # bad messages on the car's topic, published before the rest of the window
        good = store.raw_blocks(edr_id, 0, 1)
        for payload in (
            b"\xff not cbor",
            chunk_message("car-999", edr_id, 4, chunks, 300, AXES, good),  # another vehicle
            chunk_message(vehicle, edr_id, chunks, chunks, 300, AXES, good),  # past the end
        ):
            _publish(mqtt_broker, f"gyrogate/v1/{vehicle}/edr", payload)
        status = asyncio.run(second_run())
    finally:
        _stop(sub, worker, pool)
    assert store.window(edr_id).acknowledged
    # after the restart only the parts not accepted went: the summary and the first three
    # chunks once each, every other chunk once, and the fleet stored each once
    assert status["edr"]["summaries_acked"] == 0
    assert status["edr"]["chunks_acked"] == chunks - 3
    sent: dict[tuple, int] = {}
    for _, _, p in sub.messages:
        try:
            m = parse_message(p, vehicle)
        except EdrWireError:
            continue
        key = (m["type"], m.get("chunk"))
        sent[key] = sent.get(key, 0) + 1
    assert sent == {("edr_summary", None): 1, **{("edr_chunk", c): 1 for c in range(chunks)}}
    fleet_store = EdrFleetStore(fleet.engine)
    assert fleet_store.blocks(vehicle, edr_id) == store.raw_blocks(edr_id, 0, 10_000)
    assert fleet_store.window(vehicle, edr_id)["chunks_stored"] == chunks
    totals = worker.rejects.totals
    assert (totals["edr_bad_cbor"], totals["edr_wrong_vehicle"], totals["edr_out_of_range"]) == (
        1,
        1,
        1,
    )
    store.close()
    outbox.close()
    fleet.close()


async def _wait_chunks(fleet, vehicle, edr_id, n) -> bool:
    store = EdrFleetStore(fleet.engine)
    while True:
        win = store.window(vehicle, edr_id)
        if win is not None and win["chunks_stored"] >= n:
            return not win["complete"]
        await asyncio.sleep(0.05)


def test_the_summary_goes_before_a_heading_backlog_and_chunks_keep_within_their_share(
    tmp_path,
    mqtt_broker,  # noqa: F811
):
    from gyrogate.bench.uplink_rig import make_record

    vehicle = "car-103"
    store, edr_id = _window(tmp_path, post_s=2.0)
    upload = EdrUploadQueue.open(store)
    outbox = BlockStore.open(tmp_path / "gyrogate.db")
    t0 = time.time() - 600.0
    for i in range(300):
        outbox.add_heading_record(make_record(i, t_unix_s=t0 + i, vehicle=vehicle))
    sub = Subscriber(mqtt_broker.host, mqtt_broker.port, topic=f"gyrogate/v1/{vehicle}/+")
    pool, in_storage = _single_thread()

    async def main():
        async with UplinkService(
            outbox, _car_settings(mqtt_broker), vehicle, edr=upload, in_storage=in_storage
        ) as up:
            chunks = _chunks(store, edr_id)
            assert await until(
                lambda: up.pump.stats.edr_chunks_acked == chunks and outbox.outbox_count() == 0,
                60.0,
            )

    try:
        asyncio.run(main())
    finally:
        _stop(sub, None, pool)
    topics = [(t.rpartition("/")[2], len(p)) for _, t, p in sub.messages if "/status" not in t]
    assert topics[0][0] == "edr"  # the summary, before any of the 300 records
    # while records waited, the chunks' bytes stayed within their share (edr_share 0.5: at
    # most the records' own bytes, plus what the credit may save up and one chunk)
    last_heading = max(i for i, (kind, _) in enumerate(topics) if kind == "heading")
    edr_bytes = sum(n for kind, n in topics[1:last_heading] if kind == "edr")
    heading_bytes = sum(n for kind, n in topics[:last_heading] if kind == "heading")
    assert edr_bytes <= heading_bytes + 8192 + 3000  # + the credit's cap and one chunk
    upload.close()
    store.close()
    outbox.close()
