"""MQTT over the modem emulator: TLS with the real server name and a per-vehicle login, the
last will when the link dies, MQTT 3.1.1 for a broker without version 5."""

from __future__ import annotations

import asyncio
import json
import subprocess
import time

import pytest
import serial

from gyrogate.bench.mqtt_broker import run_broker
from gyrogate.bench.uplink_rig import Subscriber, make_record, rig_settings
from gyrogate.sim.leon_g100 import LeonEmulator
from gyrogate.storage import BlockStore
from gyrogate.uplink.service import UplinkService
from gyrogate.uplink.settings import MqttSettings
from tests._broker import mqtt_broker  # noqa: F401

FAST_LINK = {"rtt_min_s": 0.05, "rtt_max_s": 0.1, "up_bps": 200_000.0, "down_bps": 400_000.0}


async def until(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        await asyncio.sleep(0.05)
    return pred()


def run_service(store, settings, body):
    async def main():
        with LeonEmulator(**FAST_LINK) as emu:
            port = serial.Serial(emu.port, 115200, timeout=0)
            try:
                async with UplinkService(store, settings, "car-001", serial_port=port) as up:
                    return await body(up, emu)
            finally:
                port.close()

    return asyncio.run(main())


def make_ca_and_server_cert(tmp_path):
    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=tmp_path)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=test CA",
        "-keyout", "ca.key", "-out", "ca.crt")  # fmt: skip
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=localhost",
        "-keyout", "server.key", "-out", "server.csr")  # fmt: skip
    (tmp_path / "ext.cnf").write_text("subjectAltName=DNS:localhost\n")
    ssl("x509", "-req", "-in", "server.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
        "-CAcreateserial", "-days", "2", "-extfile", "ext.cnf", "-out", "server.crt")  # fmt: skip
    return tmp_path / "ca.crt", tmp_path / "server.crt", tmp_path / "server.key"


@pytest.mark.slow
@pytest.mark.skipif(subprocess.run(["which", "openssl"]).returncode != 0, reason="no openssl")
def test_tls_with_login_through_the_modem_checks_the_real_server_name(tmp_path):
    ca, cert, key = make_ca_and_server_cert(tmp_path)
    users = {"car-001": "s3cret", "reader": "r"}
    with run_broker(tls_cert_key=(str(cert), str(key)), users=users) as broker:
        mqtt_settings = MqttSettings(
            host="localhost",
            port=broker.port,
            tls=True,
            ca_file=str(ca),
            username="car-001",
            password="s3cret",
        )
        import paho.mqtt.client as mqtt
        from paho.mqtt.enums import CallbackAPIVersion

        got: list[bytes] = []
        sub = mqtt.Client(CallbackAPIVersion.VERSION2)
        sub.username_pw_set("reader", "r")
        sub.tls_set(ca_certs=str(ca))
        sub.on_message = lambda c, u, m: got.append(m.payload)
        sub.connect("localhost", broker.port)
        sub.subscribe("gyrogate/v1/car-001/heading", qos=1)
        sub.loop_start()
        time.sleep(0.3)
        with BlockStore.open(tmp_path / "gw.db") as store:
            stored = [store.add_heading_record(make_record(i)) for i in range(3)]

            async def body(up, emu):
                assert await until(lambda: store.outbox_count() == 0, 30), up.status()
                return up.status()

            status = run_service(store, rig_settings("", 0, mqtt_settings), body)
        sub.loop_stop()
        sub.disconnect()
    assert status["publisher"]["connects"] >= 1
    assert [rec for p in got for rec in json.loads(p)] == [r.to_wire() for r in stored]

    # A wrong password is refused: nothing leaves the outbox.
    with run_broker(tls_cert_key=(str(cert), str(key)), users=users) as broker:
        bad = MqttSettings(
            host="localhost", port=broker.port, tls=True, ca_file=str(ca),
            username="car-001", password="wrong",
        )  # fmt: skip
        with BlockStore.open(tmp_path / "gw2.db") as store:
            store.add_heading_record(make_record(0))

            async def body_bad(up, emu):
                await asyncio.sleep(3.0)
                return up.status()

            status = run_service(store, rig_settings("", 0, bad), body_bad)
            assert store.outbox_count() == 1
    assert status["publisher"]["connects"] == 0
    assert (
        "refused" in (status["publisher"]["last_error"] or "") or status["publisher"]["last_error"]
    )


def test_last_will_says_offline_when_the_link_dies_and_online_comes_back(
    tmp_path,
    mqtt_broker,  # noqa: F811
):
    sub = Subscriber(mqtt_broker.host, mqtt_broker.port)
    settings = rig_settings(mqtt_broker.host, mqtt_broker.port)
    settings = settings.__class__(
        **{**settings.__dict__, "mqtt": MqttSettings(host="localhost", port=mqtt_broker.port)}
    )
    topic = "gyrogate/v1/car-001/status"

    def onlines() -> list[bool]:
        return [json.loads(p)["online"] for t, p, _ in sub.status_history if t == topic]

    with BlockStore.open(tmp_path / "gw.db") as store:

        async def body(up, emu):
            assert await until(lambda: onlines()[-1:] == [True], 20), up.status()
            emu.inject("socket_closed")  # the TCP connection dies without a DISCONNECT
            assert await until(lambda: False in onlines(), 10), onlines()
            assert await until(lambda: onlines()[-1:] == [True], 20), up.status()
            rec = store.add_heading_record(make_record(1))
            up.offer(rec)
            assert await until(lambda: rec.seq in sub.seqs(), 10)
            return up.status()

        status = run_service(store, settings, body)
    sub.close()
    assert status["publisher"]["connects"] >= 2
    assert onlines()[:3] == [True, False, True]


@pytest.mark.slow
def test_broker_without_mqtt5_gets_3_1_1(tmp_path):
    with run_broker(prefer="amqtt") as broker:
        sub = Subscriber(broker.host, broker.port)
        settings = rig_settings(broker.host, broker.port)
        with BlockStore.open(tmp_path / "gw.db") as store:
            stored = [store.add_heading_record(make_record(i)) for i in range(3)]

            async def body(up, emu):
                assert await until(lambda: store.outbox_count() == 0, 40), up.status()
                return up.status()

            status = run_service(store, settings, body)
        assert sub.wait_for(3, 5)
        sub.close()
    assert status["publisher"]["protocol"] == "3.1.1"
    assert sorted(set(sub.seqs())) == [r.seq for r in stored]
