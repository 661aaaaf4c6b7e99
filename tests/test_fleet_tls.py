"""TLS: the broker's TLS listener (with the password file) and the fleet server's HTTPS, with
certificates of a throwaway CA; clients verify the server with the CA file."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import ssl
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import httpx
import paho.mqtt.client as mqtt
import pytest

from gyrogate.cli import main
from gyrogate.fleet import broker_auth
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.mqtt_ingest import MqttIngestWorker
from gyrogate.fleet.operators import add_operator
from gyrogate.fleet.settings import FleetSettings
from gyrogate.uplink.mqtt import MqttPublisher
from gyrogate.uplink.settings import MqttSettings

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_broker import MOSQUITTO, configured_broker, free_port
from _fleet_records import batch, wait_for, wire
from _fleet_server import running_server
from _tls import make_pki

NOW = float(int(time.time()))


def gateway_client(port: int, ca_file: Path, username: str, password: str):
    """A paho client with TLS as the gateway's uplink makes it (uplink/mqtt.py): a default
    context on the CA file, so the certificate and the host name (SNI) are verified."""
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
    client.username_pw_set(username, password)
    client.tls_set_context(ssl.create_default_context(cafile=str(ca_file)))
    connack = threading.Event()
    result = {}

    def on_connect(_c, _u, _flags, reason_code, _props):
        result["reason"] = reason_code
        connack.set()

    client.on_connect = on_connect
    client.connect("localhost", port)
    client.loop_start()
    return client, connack, result


async def _gateway_session(settings: MqttSettings, first_seq: int) -> MqttPublisher:
    """Connect as the gateway does, send one batch of 3 records, stop cleanly."""
    publisher = MqttPublisher("car-a", settings, reconnect_initial_s=0.2, connect_timeout_s=20)
    task = asyncio.create_task(publisher.run())
    try:
        async with asyncio.timeout(30):
            while not publisher.ready():
                await asyncio.sleep(0.05)
        recs = [wire("car-a", seq=first_seq + i, t_s=NOW - 1) for i in range(3)]
        await publisher.send([], batch(recs))
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    return publisher


@pytest.mark.skipif(not Path(MOSQUITTO).exists(), reason="needs mosquitto")
def test_gateway_and_worker_connect_over_tls_with_passwords(tmp_path, capsys):
    pki = make_pki(tmp_path / "pki")
    url = str(tmp_path / "f.db")
    db = FleetDB.open(url)
    token = broker_auth.add_vehicle(db, "car-a")
    worker_pw = broker_auth.add_worker(db, "ingest")
    plain_port, tls_port = free_port(), free_port()
    conf_dir = tmp_path / "broker"
    args = ["fleet", "broker-config", "--db", url, "--out", str(conf_dir)]
    args += ["--listen", f"127.0.0.1:{plain_port}", "--tls-listen", f"127.0.0.1:{tls_port}"]
    args += ["--tls-cert", str(pki.cert_file), "--tls-key", str(pki.key_file)]
    assert main(args) == 0
    capsys.readouterr()
    with configured_broker(conf_dir, plain_port, tls_port=tls_port) as broker:
        settings = replace(
            FleetSettings(),
            mqtt=f"localhost:{tls_port}",
            mqtt_ca_file=str(pki.ca_file),
            mqtt_username="ingest",
            mqtt_password=worker_pw,
            group="tls",
        )
        worker = MqttIngestWorker(db, settings, "tls-worker")
        worker.start()
        client = None
        try:
            assert worker.subscribed.wait(20), "the worker did not connect over TLS"
            client, connack, result = gateway_client(tls_port, pki.ca_file, "car-a", token)
            assert connack.wait(20) and not result["reason"].is_failure
            recs = batch([wire("car-a", seq=i, t_s=NOW - 5 + i) for i in range(4)])
            client.publish("gyrogate/v1/car-a/heading", recs, qos=1).wait_for_publish(20)
            wait_for(lambda: db.count() == 4, 20)
            client.loop_stop()
            client.disconnect()
            client = None

            # The gateway's own uplink: its records, its online status and its goodbye
            # (the retained offline status) are all within its ACL.
            uplink = replace(
                MqttSettings(),
                host="localhost",
                port=tls_port,
                username="car-a",
                password=token,
                tls=True,
                ca_file=str(pki.ca_file),
            )
            publisher = asyncio.run(_gateway_session(uplink, 10))
            assert publisher.goodbye == "acknowledged" and publisher.acks >= 1
            wait_for(lambda: db.count() == 7, 20)
            wait_for(lambda: [s["online"] for s in db.statuses_since(None)] == [False], 20)
            # the right password but a server this CA did not sign: no connection
            other = make_pki(tmp_path / "other", "another CA")
            stranger = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
            stranger.username_pw_set("car-a", token)
            stranger.tls_set_context(ssl.create_default_context(cafile=str(other.ca_file)))
            with pytest.raises(ssl.SSLCertVerificationError):
                stranger.connect("localhost", tls_port)
            assert broker.process.poll() is None
        finally:
            if client is not None:
                client.loop_stop()
                client.disconnect()
            worker.stop()
            db.close()


def test_https_verifies_with_the_ca_and_the_cookie_is_secure(tmp_path):
    pki = make_pki(tmp_path / "pki")
    db = FleetDB.open(str(tmp_path / "f.db"))
    add_operator(db, "alice", "correct horse battery staple")
    settings = replace(
        FleetSettings(), http_tls_cert=str(pki.cert_file), http_tls_key=str(pki.key_file)
    )
    try:
        with running_server(db, settings) as base:
            assert base.startswith("https://")
            ctx = ssl.create_default_context(cafile=str(pki.ca_file))
            by_name = base.replace("127.0.0.1", "localhost")  # SNI and the DNS name
            for where in (base, by_name):
                assert httpx.get(f"{where}/healthz", verify=ctx).status_code == 200
            with pytest.raises(httpx.ConnectError):
                httpx.get(f"{base}/healthz")  # the system's CAs do not know this one
            form = {"name": "alice", "password": "correct horse battery staple"}
            r = httpx.post(f"{by_name}/login", data=form, verify=ctx, headers={"Origin": by_name})
            assert r.status_code == 303
            assert "Secure" in r.headers["set-cookie"] and "HttpOnly" in r.headers["set-cookie"]
    finally:
        db.close()


def test_serve_takes_tls_cert_and_key(tmp_path):
    pki = make_pki(tmp_path / "pki")
    db = str(tmp_path / "f.db")
    port = free_port()
    cmd = [sys.executable, "-m", "gyrogate", "fleet", "serve", "--db", db, "--mqtt", "",
           "--http", f"127.0.0.1:{port}"]  # fmt: skip
    bad = subprocess.run(
        [*cmd, "--tls-cert", str(pki.cert_file), "--tls-key", str(pki.ca_file)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "https certificate" in bad.stderr
    proc = subprocess.Popen(
        [*cmd, "--tls-cert", str(pki.cert_file), "--tls-key", str(pki.key_file)],
        stderr=subprocess.DEVNULL,
    )
    ctx = ssl.create_default_context(cafile=str(pki.ca_file))
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                r = httpx.get(f"https://localhost:{port}/healthz", verify=ctx, timeout=2)
                if r.status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        assert httpx.get(f"https://localhost:{port}/api/v1/vehicles", verify=ctx).status_code == 401
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
