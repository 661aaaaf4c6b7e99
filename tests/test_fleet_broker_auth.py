"""The broker decides who a vehicle is: a real mosquitto with the password and ACL files that
`gyrogate fleet broker-config` writes from the fleet database."""

from __future__ import annotations

import json
import os
import signal
import stat
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest

from gyrogate.cli import main
from gyrogate.fleet import broker_auth
from gyrogate.fleet.commands import CommandSender
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.mqtt_ingest import MqttIngestWorker
from gyrogate.fleet.settings import FleetSettings

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_broker import MOSQUITTO, configured_broker, free_port
from _fleet_records import batch, wait_for, wire

pytestmark = pytest.mark.skipif(not Path(MOSQUITTO).exists(), reason="needs mosquitto")
NOW = float(int(time.time()))


class Car:
    """A paho client as the gateway's uplink makes it: its own account, its will on its
    own retained status topic."""

    def __init__(self, port: int, username: str | None, password: str | None, *, will=None):
        self.client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2, client_id=f"t-{username}", protocol=mqtt.MQTTv5
        )
        if username is not None:
            self.client.username_pw_set(username, password)
        if will is not None:
            self.client.will_set(*will, qos=1, retain=True)
        self.connack = threading.Event()
        self.reason = None
        self.pubacks: dict[int, object] = {}
        self.client.on_connect = self._on_connect
        self.client.on_publish = self._on_publish
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()

    def _on_connect(self, _c, _u, _flags, reason_code, _props) -> None:
        self.reason = reason_code
        self.connack.set()

    def _on_publish(self, _c, _u, mid, reason_code, _props) -> None:
        self.pubacks[mid] = reason_code

    def accepted(self) -> bool:
        assert self.connack.wait(20), "no CONNACK"
        return not self.reason.is_failure

    def subscribe(self, topic: str) -> list:
        """The messages that arrive on `topic` (the list fills as they come)."""
        got: list = []
        self.client.message_callback_add(topic, lambda _c, _u, msg: got.append(msg))
        self.client.subscribe(topic, qos=1)
        return got

    def publish(self, topic: str, payload: bytes, retain: bool = False):
        info = self.client.publish(topic, payload, qos=1, retain=retain)
        wait_for(lambda: info.mid in self.pubacks, 20)
        return self.pubacks[info.mid]

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


def _records(vehicle: str, n: int) -> bytes:
    return batch([wire(vehicle, seq, NOW) for seq in range(n)])


def _status(vehicle: str, online: bool) -> bytes:
    return json.dumps({"v": 1, "vehicle": vehicle, "online": online, "t_unix_s": NOW}).encode()


@pytest.fixture
def fleet(tmp_path):
    db = FleetDB.open(str(tmp_path / "f.db"))
    tokens = {v: broker_auth.add_vehicle(db, v) for v in ("car-a", "car-b")}
    worker_pw = broker_auth.add_worker(db, "ingest")
    port = free_port()
    conf_dir = tmp_path / "broker"
    broker_auth.write_broker_config(
        db, conf_dir, "gyrogate/v1", [broker_auth.Listener("127.0.0.1", port)]
    )
    with configured_broker(conf_dir, port) as broker:
        settings = replace(
            FleetSettings(),
            mqtt=broker.address,
            group="g",
            mqtt_username="ingest",
            mqtt_password=worker_pw,
        )
        worker = MqttIngestWorker(db, settings, "g-worker")
        worker.start()
        assert worker.subscribed.wait(20), "the worker account may not subscribe"
        tokens["ingest"] = worker_pw
        try:
            yield db, tokens, broker, conf_dir, port
        finally:
            worker.stop()
            db.close()


def test_a_car_publishes_only_as_itself_and_the_worker_ingests_it(fleet):
    db, tokens, _broker, _dir, port = fleet
    car_a = Car(port, "car-a", tokens["car-a"])
    assert car_a.accepted()
    try:
        # car A writing B's records and marking B offline: refused by the broker.
        forged = car_a.publish("gyrogate/v1/car-b/heading", _records("car-b", 5))
        assert forged.is_failure and forged.getName() == "Not authorized"
        assert car_a.publish("gyrogate/v1/car-b/status", _status("car-b", False), True).is_failure
        # its own records and status are stored
        ok = car_a.publish("gyrogate/v1/car-a/heading", _records("car-a", 3))
        assert not ok.is_failure
        assert not car_a.publish(
            "gyrogate/v1/car-a/status", _status("car-a", True), True
        ).is_failure
        wait_for(lambda: db.count() == 3, 20)
        wait_for(lambda: any(s["vehicle"] == "car-a" for s in db.statuses_since(None)), 20)
        assert db.latest("car-b") is None
        assert {s["vehicle"] for s in db.statuses_since(None)} == {"car-a"}
    finally:
        car_a.close()


def test_the_gateway_will_is_within_its_acl(fleet):
    db, tokens, _broker, _dir, port = fleet
    car_b = Car(
        port, "car-b", tokens["car-b"], will=("gyrogate/v1/car-b/status", _status("car-b", False))
    )
    assert car_b.accepted()
    assert not car_b.publish("gyrogate/v1/car-b/status", _status("car-b", True), True).is_failure
    wait_for(lambda: [s["online"] for s in db.statuses_since(None)] == [True], 20)
    # a lost connection: the broker publishes the will, allowed by car B's ACL
    car_b.client.loop_stop()
    car_b.client.socket().close()
    wait_for(lambda: [s["online"] for s in db.statuses_since(None)] == [False], 30)


def test_the_fleet_account_sends_commands_and_reads_acks_a_car_reads_only_its_own(fleet):
    db, tokens, _broker, _dir, port = fleet
    settings = replace(
        FleetSettings(),
        mqtt=f"127.0.0.1:{port}",
        group="g",
        mqtt_username="ingest",
        mqtt_password=tokens["ingest"],
    )
    sender = CommandSender(db, settings)
    sender.start()
    car_a = Car(port, "car-a", tokens["car-a"])
    car_b = Car(port, "car-b", tokens["car-b"])
    try:
        assert sender.connected.wait(20) and car_a.accepted() and car_b.accepted()
        mine = car_a.subscribe("gyrogate/v1/car-a/cmd/#")
        spied = car_b.subscribe("gyrogate/v1/car-a/cmd/#")
        own_b = car_b.subscribe("gyrogate/v1/car-b/cmd/#")
        cmd = sender.live_tracking("car-a", 5, "op")
        wait_for(lambda: len(mine) == 1, 20, "car A's command")
        assert json.loads(mine[0].payload)["id"] == cmd["id"]
        # the acknowledgement on car A's own topic reaches the fleet account
        ack = {"v": 1, "id": cmd["id"], "vehicle": "car-a", "accepted": True, "reason": None}
        assert not car_a.publish("gyrogate/v1/car-a/ack", json.dumps(ack).encode()).is_failure
        wait_for(lambda: sender.acks == 1, 20, "the acknowledgement recorded")
        # a car may neither read another's commands nor send one
        forged = {**cmd, "vehicle": "car-b", "id": "forged"}
        sent = car_a.publish("gyrogate/v1/car-b/cmd/live-tracking", json.dumps(forged).encode())
        assert sent.is_failure
        cleared = car_a.subscribe("gyrogate/v1/car-a/cmd/#")  # the fleet cleared it once acked
        time.sleep(1.0)  # messages that must not come: nothing to wait for but a moment
        assert spied == [] and own_b == [] and all(m.payload == b"" for m in cleared)
    finally:
        sender.stop()
        car_a.close()
        car_b.close()


def test_anonymous_wrong_password_and_other_cars_token_are_refused(fleet):
    _db, tokens, _broker, _dir, port = fleet
    for username, password in [(None, None), ("car-a", "wrong"), ("car-a", tokens["car-b"])]:
        c = Car(port, username, password)
        try:
            assert not c.accepted(), username
        finally:
            c.close()


def test_a_vehicle_added_later_connects_after_config_and_sighup(fleet, tmp_path, capsys):
    db, _tokens, broker, conf_dir, port = fleet
    url = db.engine.url.database
    assert main(["fleet", "add-vehicle", "car-c", "--db", url]) == 0
    token = capsys.readouterr().out.strip()
    assert not Car(port, "car-c", token).accepted()  # the broker does not know it yet
    args = ["fleet", "broker-config", "--db", url, "--out", str(conf_dir)]
    assert main([*args, "--listen", f"127.0.0.1:{port}"]) == 0
    for name in ("passwd", "acl", "gyrogate.conf"):
        mode = stat.S_IMODE(os.stat(conf_dir / name).st_mode)
        assert mode & 0o007 == 0, f"{name} is world-readable: {oct(mode)}"
    assert token not in (conf_dir / "passwd").read_text()
    broker.process.send_signal(signal.SIGHUP)
    deadline = time.monotonic() + 30
    while True:
        car_c = Car(port, "car-c", token)
        try:
            if car_c.accepted():
                break
        finally:
            car_c.close()
        assert time.monotonic() < deadline, "car-c still refused after SIGHUP"
        time.sleep(0.2)


def test_hash_format_is_mosquittos_and_names_are_checked(tmp_path):
    h = broker_auth.mosquitto_hash("s3cret")
    assert h.startswith("$7$") and broker_auth.mosquitto_verify("s3cret", h)
    assert not broker_auth.mosquitto_verify("other", h)
    db = FleetDB.open(str(tmp_path / "f.db"))
    try:
        broker_auth.add_vehicle(db, "car-x")
        with pytest.raises(broker_auth.AccountExists):
            broker_auth.add_worker(db, "car-x")  # would get a worker's rights
        with pytest.raises(ValueError):
            broker_auth.add_worker(db, "bad name")
        with pytest.raises(ValueError):
            broker_auth.acl_text(broker_auth.accounts(db), "gyrogate/#")
    finally:
        db.close()


def test_add_worker_writes_its_password_to_a_private_file(tmp_path, capsys):
    url = str(tmp_path / "f.db")
    secret = tmp_path / "worker.secret"
    assert main(["fleet", "add-worker", "ingest", "--db", url, "--secret-file", str(secret)]) == 0
    password = secret.read_text()
    assert stat.S_IMODE(os.stat(secret).st_mode) == 0o600
    assert password not in capsys.readouterr().out
    assert main(["fleet", "add-worker", "ingest", "--db", url]) == 2  # exists: --rotate
    db = FleetDB.open(url)
    try:
        (account,) = broker_auth.accounts(db)
        assert account.role == "worker"
        assert broker_auth.mosquitto_verify(password, account.password_hash)
    finally:
        db.close()


def test_a_car_sends_only_its_own_edr_windows_and_the_worker_stores_them(fleet, tmp_path):
    from gyrogate.bench.edr_uplink import frozen_window
    from gyrogate.edr_wire import summary_message
    from gyrogate.fleet.edr import EdrFleetStore
    from gyrogate.storage.edr import EdrSettings

    db, tokens, _broker, _dir, port = fleet
    store, edr_id = frozen_window(tmp_path / "x.edr.sqlite", EdrSettings(pre_s=1.0, post_s=1.0))
    summary = store.summary(edr_id)
    store.close()
    car_a = Car(port, "car-a", tokens["car-a"])
    assert car_a.accepted()
    try:
        forged = summary_message("car-b", edr_id, 4, 14, summary)
        assert car_a.publish("gyrogate/v1/car-b/edr", forged).is_failure
        own = summary_message("car-a", edr_id, 4, 14, summary)
        assert not car_a.publish("gyrogate/v1/car-a/edr", own).is_failure
        fleet_edr = EdrFleetStore(db.engine)
        wait_for(lambda: fleet_edr.windows("car-a"), 20)
        assert fleet_edr.windows("car-b") == []
        assert not fleet_edr.window("car-a", edr_id)["complete"]  # its chunks are to come
    finally:
        car_a.close()
