"""The ingest bench's load generator speaks MQTT v5 to a real mosquitto: every QoS 1 PUBLISH
is acknowledged and mapped back to its row, past the packet ids' wrap at 65535, and a
subscriber gets every payload once."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest

from gyrogate.bench.ingest import RawMqttPublisher, _varint

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_broker import running_broker


def test_varint_is_mqtts_variable_byte_integer():
    assert [_varint(n) for n in (0, 127, 128, 16383, 16384)] == [
        b"\x00",
        b"\x7f",
        b"\x80\x01",
        b"\xff\x7f",
        b"\x80\x80\x01",
    ]


@pytest.mark.slow
def test_every_publish_is_acknowledged_and_delivered_past_the_packet_id_wrap():
    rows = 70_000
    with running_broker() as broker:
        if broker.kind != "mosquitto":
            pytest.skip("needs mosquitto")
        got: list[bytes] = []
        subscribed = threading.Event()
        sub = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
        sub.on_message = lambda _c, _u, msg: got.append(msg.payload)
        sub.on_subscribe = lambda *a: subscribed.set()
        sub.connect(broker.host, broker.port)
        sub.loop_start()
        try:
            sub.subscribe("raw/#", 0)
            assert subscribed.wait(30)
            pub = RawMqttPublisher(broker.host, broker.port, "raw-test", rows)
            try:
                for row in range(rows):
                    # a large one now and then: a remaining length of more than one byte
                    payload = f"{row}:".encode() + b"x" * (300 if row % 1000 == 0 else 0)
                    pub.send(row, RawMqttPublisher.packet(f"raw/{row % 7}", payload, row))
                pub.wait_acked(rows, 60.0)
            finally:
                pub.close()
            assert pub.acked.all()
            deadline = time.monotonic() + 60
            while len(got) < rows and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            sub.loop_stop()
            sub.disconnect()
    assert sorted(int(p.split(b":")[0]) for p in got) == list(range(rows))
