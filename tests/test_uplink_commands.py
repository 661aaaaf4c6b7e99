"""The downlink: a live-tracking command on the car's own command topic, retained with an MQTT
v5 message expiry, reaches a car that connects later (real mosquitto), is validated in one
place, applied, acknowledged; unknown, malformed and expired ones are refused and counted."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from gyrogate.bench.mqtt_broker import run_broker
from gyrogate.daemon.record_policy import RecordSelector
from gyrogate.uplink.commands import CommandDesk, CommandRefused, parse_command
from gyrogate.uplink.mqtt import MqttPublisher
from gyrogate.uplink.settings import MqttSettings

NOW = 1_800_000_000.0


def cmd(**kw) -> bytes:
    obj = {"v": 1, "id": "c-1", "vehicle": "car-001", "kind": "live_tracking"}
    obj["until_unix_s"] = NOW + 600
    obj.update(kw)
    return json.dumps(obj).encode()


@pytest.mark.parametrize(
    ("payload", "topic_kind", "reason"),
    [
        (b"{not json", "live-tracking", "malformed"),
        (b"[1, 2]", "live-tracking", "malformed"),
        (cmd(v=2), "live-tracking", "bad_version"),
        (cmd(id=""), "live-tracking", "malformed"),
        (cmd(vehicle="car-002"), "live-tracking", "wrong_vehicle"),
        (cmd(kind="reboot"), "reboot", "unknown_kind"),
        (cmd(), "reboot", "unknown_kind"),
        (cmd(until_unix_s="soon"), "live-tracking", "malformed"),
        (cmd(until_unix_s=float("nan")), "live-tracking", "malformed"),
        (cmd(until_unix_s=NOW - 1), "live-tracking", "expired"),
        (cmd(until_unix_s=NOW + 5 * 3600), "live-tracking", "too_long"),
        (b"x" * 2000, "live-tracking", "oversize"),
    ],
)
def test_a_bad_command_is_refused_with_its_reason(payload, topic_kind, reason):
    with pytest.raises(CommandRefused) as err:
        parse_command(payload, topic_kind, "car-001", NOW)
    assert err.value.reason == reason


def test_the_desk_applies_counts_and_acknowledges():
    selector = RecordSelector()
    desk = CommandDesk("car-001", clock=lambda: NOW)
    refused = desk.handle("gyrogate/v1/car-001/cmd/live-tracking", cmd())
    assert refused["accepted"] is False and refused["reason"] == "unavailable"
    desk.on_live_tracking = selector.go_live
    ack = desk.handle("gyrogate/v1/car-001/cmd/live-tracking", cmd())
    assert ack == {
        "v": 1,
        "id": "c-1",
        "vehicle": "car-001",
        "accepted": True,
        "reason": None,
        "t_unix_s": NOW,
    }
    assert selector.status()["live_until_unix_s"] == NOW + 600
    late = desk.handle("gyrogate/v1/car-001/cmd/live-tracking", cmd(id="c-2", until_unix_s=1.0))
    assert (late["id"], late["accepted"], late["reason"]) == ("c-2", False, "expired")
    st = desk.status()
    assert st["accepted"] == 1 and st["refused"] == {"unavailable": 1, "expired": 1}
    assert st["live_until_unix_s"] == NOW + 600 and "expired" in st["last_refused"]


def _retain(port: int, topic: str, payload: bytes, expiry_s: int) -> None:
    c = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5, client_id="fleet-cmd")
    c.connect("127.0.0.1", port)
    c.loop_start()
    props = Properties(PacketTypes.PUBLISH)
    props.MessageExpiryInterval = expiry_s
    c.publish(topic, payload, qos=1, retain=True, properties=props).wait_for_publish(5)
    c.disconnect()
    c.loop_stop()


@pytest.mark.slow
def test_a_car_offline_when_asked_gets_the_command_when_it_connects():
    with run_broker() as broker:
        if broker.kind != "mosquitto":
            pytest.skip("needs mosquitto (MQTT v5 retained messages with expiry)")
        now = time.time()
        good = cmd(until_unix_s=now + 300)
        _retain(broker.port, "gyrogate/v1/car-001/cmd/live-tracking", good, 300)
        _retain(broker.port, "gyrogate/v1/car-001/cmd/reboot", cmd(id="c-9", kind="reboot"), 300)
        acks: list[dict] = []
        got_acks = threading.Event()
        sub = mqtt.Client(CallbackAPIVersion.VERSION2, client_id="fleet-acks")

        def on_message(_c, _u, msg):
            acks.append(json.loads(msg.payload))
            if len(acks) >= 2:
                got_acks.set()

        sub.on_message = on_message
        sub.connect("127.0.0.1", broker.port)
        sub.subscribe("gyrogate/v1/+/ack", qos=1)
        sub.loop_start()
        lives: list[float] = []

        async def main() -> dict:
            pub = MqttPublisher("car-001", MqttSettings(host="127.0.0.1", port=broker.port))
            pub.commands.on_live_tracking = lives.append
            task = asyncio.ensure_future(pub.run())
            try:
                deadline = time.monotonic() + 10
                while not got_acks.is_set() and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)
                return pub.status()
            finally:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)

        status = asyncio.run(main())
        sub.loop_stop()
        sub.disconnect()
    assert lives == [pytest.approx(now + 300)]
    by_id = {a["id"]: a for a in acks}
    assert by_id["c-1"]["accepted"] is True
    assert (by_id["c-9"]["accepted"], by_id["c-9"]["reason"]) == (False, "unknown_kind")
    assert status["commands"]["accepted"] == 1
    assert status["commands"]["refused"] == {"unknown_kind": 1}


@pytest.mark.slow
def test_live_tracking_sends_each_record_at_once_even_with_a_batch_age(tmp_path):
    """With max_batch_age_s the records wait to share a message; a live-tracking command
    turns that off until its end, so the 1 Hz records go one a message."""
    from gyrogate.bench.uplink_rig import Subscriber, make_record
    from gyrogate.storage import BlockStore
    from gyrogate.uplink.service import UplinkService
    from gyrogate.uplink.settings import PumpSettings, UplinkSettings
    from gyrogate.uplink.wire import decode_batch

    with run_broker() as broker:
        if broker.kind != "mosquitto":
            pytest.skip("needs mosquitto (MQTT v5 retained messages with expiry)")
        sub = Subscriber(broker.host, broker.port)
        settings = UplinkSettings(
            transport="direct",
            mqtt=MqttSettings(host=broker.host, port=broker.port),
            pump=PumpSettings(idle_s=0.05, max_batch_age_s=5.0),
        )
        lives: list[float] = []

        async def main(store) -> None:
            async with UplinkService(store, settings, "car-001") as up:
                up.live_tracking = lives.append  # what the daemon sets (the policy's go_live)
                deadline = time.monotonic() + 10
                while not up.publisher.ready() and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)
                _retain(
                    broker.port,
                    "gyrogate/v1/car-001/cmd/live-tracking",
                    cmd(until_unix_s=time.time() + 60),
                    60,
                )
                while not lives and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)
                for i in range(4):
                    up.offer(store.add_heading_record(make_record(i)))
                    await asyncio.sleep(0.3)
                while store.outbox_count() and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)

        with BlockStore.open(tmp_path / "gw.db") as store:
            asyncio.run(main(store))
            assert store.outbox_count() == 0
        sub.close()
    assert len(lives) == 1
    sizes = [len(decode_batch(p)) for _, _, p in sub.messages]
    assert sizes == [1, 1, 1, 1]  # one a message: nothing waited for the batch age


def _edr_ack(**kw) -> bytes:
    obj = {"v": 1, "id": "edr-7", "vehicle": "car-001", "kind": "edr_ack", "edr_id": 7}
    obj.update(kw)
    return json.dumps(obj).encode()


@pytest.mark.parametrize("edr_id", [0, -1, "7", 7.0, True, None, 2**63])
def test_an_edr_ack_without_a_sound_window_id_is_malformed(edr_id):
    with pytest.raises(CommandRefused) as err:
        parse_command(_edr_ack(edr_id=edr_id), "edr-ack", "car-001", NOW)
    assert err.value.reason == "malformed"


def test_an_edr_ack_is_applied_through_the_recorder_and_an_unknown_window_refused():
    held = {7: "acknowledged", 8: "already"}
    desk = CommandDesk("car-001", clock=lambda: NOW)
    topic = "gyrogate/v1/car-001/cmd/edr-ack/{}"

    async def acknowledge(edr_id: int) -> str:
        return held.get(edr_id, "unknown")

    async def main():
        refused = await desk.handle_async(topic.format(7), _edr_ack())
        assert (refused["accepted"], refused["reason"]) == (False, "unavailable")
        desk.on_edr_ack = acknowledge
        acks = [await desk.handle_async(topic.format(n), _edr_ack(id=f"edr-{n}", edr_id=n))
                for n in (7, 8, 9)]  # fmt: skip
        return acks

    acks = asyncio.run(main())
    assert [(a["id"], a["accepted"], a["reason"]) for a in acks] == [
        ("edr-7", True, None),
        ("edr-8", True, None),  # acknowledged before (a retained copy): accepted again
        ("edr-9", False, "unknown_edr"),
    ]
    assert desk.edr_acks == 2 and desk.refused == {"unavailable": 1, "unknown_edr": 1}
    # the synchronous path takes only what needs no waiting
    assert desk.handle(topic.format(7), _edr_ack())["reason"] == "unavailable"
    # another kind's topic: refused
    assert desk.handle("gyrogate/v1/car-001/cmd/live-tracking", _edr_ack())["reason"] == (
        "unknown_kind"
    )
