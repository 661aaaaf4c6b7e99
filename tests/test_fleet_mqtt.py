"""MQTT ingest against a real broker (mosquitto on a private port; amqtt when it is absent)."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest

from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.mqtt_ingest import MqttIngestWorker
from gyrogate.fleet.settings import FleetSettings

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_broker import running_broker
from _fleet_records import PG_URL, batch, pg_schema, pg_unavailable, wait_for, wire

NOW = float(int(time.time()))


@pytest.fixture(scope="module")
def broker():
    with running_broker() as b:
        yield b


def publisher(broker) -> mqtt.Client:
    c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
    c.max_inflight_messages_set(1000)
    c.connect(broker.host, broker.port)
    c.loop_start()
    return c


def settings_for(broker, group, **kw) -> FleetSettings:
    return replace(FleetSettings(), mqtt=broker.address, group=group, **kw)


class SpyDB(FleetDB):
    """Records the order of commits and lets a test hold commits back."""

    def __init__(self, engine, events):
        super().__init__(engine)
        self.events = events
        self.gate = threading.Event()
        self.gate.set()

    def insert_rows(self, rows, **kw):
        self.gate.wait()
        result = super().insert_rows(rows, **kw)
        self.events.append(("commit", {(r["vehicle"], r["seq"]) for r in rows}))
        return result


def test_worker_stores_acks_after_commit_and_counts_rejects(broker, tmp_path):
    events: list = []
    base = FleetDB.open(str(tmp_path / "f.db"))
    base.register_vehicles([f"car-{v}" for v in range(3)])
    db = SpyDB(base.engine, events)
    worker = MqttIngestWorker(db, settings_for(broker, "t1"), "t1-worker")
    acked: list[int] = []
    real_acks = worker._send_pubacks

    def spy_acks(mids):
        for mid in mids:
            events.append(("ack", mid))
            acked.append(mid)
        return real_acks(mids)

    worker._send_pubacks = spy_acks
    worker.start()
    pub = publisher(broker)
    try:
        assert worker.subscribed.wait(10)
        db.gate.clear()  # hold commits: nothing may be acked meanwhile
        infos = []
        for v in range(3):
            vid = f"car-{v}"
            for k in range(4):
                recs = [wire(vid, seq=k * 5 + i, t_s=NOW - 100 + k * 5 + i) for i in range(5)]
                infos.append(pub.publish(f"gyrogate/v1/{vid}/heading", batch(recs), qos=1))
        for info in infos:
            info.wait_for_publish(5)
        time.sleep(0.5)
        assert acked == [] and base.count() == 0
        db.gate.set()
        wait_for(lambda: base.count() == 60, what="60 records")
        wait_for(lambda: len(acked) == 12, what="12 acks")
        # The first event is a commit: nothing was acknowledged before its records were stored.
        assert events[0][0] == "commit"
        assert {k for e in events if e[0] == "commit" for k in e[1]} >= {
            (f"car-{v}", s) for v in range(3) for s in range(20)
        }
        assert base.latest("car-2")["seq"] == 19

        # Bad input: counted by reason, the worker keeps going.
        pub.publish("gyrogate/v1/car-0/heading", b"{not json", qos=1).wait_for_publish(5)
        pub.publish("gyrogate/v1/car-0/heading", batch([wire("car-9", seq=1, t_s=NOW)]), qos=1)
        pub.publish(
            "gyrogate/v1/car-0/heading", batch([wire("car-0", seq=99, t_s=NOW, lat=123.0)]), qos=1
        )
        pub.publish("gyrogate/v1/car-0/heading", batch([wire("car-0", seq=100, t_s=NOW)]), qos=1)
        wait_for(lambda: base.count() == 61, what="the good record after the bad ones")
        wait_for(lambda: len(acked) == 16, what="bad messages acknowledged too")
        assert worker.rejects.totals == {"bad_json": 1, "vehicle_mismatch": 1, "out_of_range": 1}
    finally:
        pub.disconnect()
        worker.stop()
    assert base.reject_totals() == {"bad_json": 1, "vehicle_mismatch": 1, "out_of_range": 1}
    assert worker.stats.records == 61
    base.close()


def _start_worker(broker, db_args, group, client_id, log_path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "gyrogate", "fleet", "worker", *db_args,
           "--mqtt", broker.address, "--group", group, "--client-id", client_id]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(log_path, "ab"))


@pytest.mark.slow
def test_two_workers_one_killed_lose_nothing_store_nothing_twice(broker, tmp_path):
    """SIGKILL one of two workers mid-stream, restart it under its client id (as systemd
    would): every record stored exactly once."""
    if pg_unavailable() is not None:
        pytest.skip(pg_unavailable())
    with pg_schema() as schema:
        db_args = ["--db", PG_URL, "--pg-schema", schema]
        db = FleetDB.open(PG_URL, pg_schema=schema)
        db.register_vehicles([f"car-{v:03d}" for v in range(20)])
        group = "kill"
        logs = tmp_path / "workers.log"
        a = _start_worker(broker, db_args, group, "kill-a", logs)
        b = _start_worker(broker, db_args, group, "kill-b", logs)
        pub = publisher(broker)
        try:
            # Both subscribed before the stream starts (a share group without a member drops
            # what is published to it).
            try:
                wait_for(lambda: logs.read_text().count('"subscribed"') >= 2, 180, "subscribed")
            except AssertionError:
                codes = [a.poll(), b.poll()]
                raise AssertionError(
                    f"both workers subscribed: exit codes {codes}, log:\n{logs.read_text()[-4000:]}"
                ) from None
            vehicles, rounds, per_batch = 20, 60, 5
            expected = set()
            killed = restarted = None
            for k in range(rounds):
                for v in range(vehicles):
                    vid = f"car-{v:03d}"
                    recs = [
                        wire(vid, seq=k * per_batch + i, t_s=NOW - 1000 + k)
                        for i in range(per_batch)
                    ]
                    expected |= {(vid, r["seq"]) for r in recs}
                    pub.publish(f"gyrogate/v1/{vid}/heading", batch(recs), qos=1)
                time.sleep(0.02)
                if k == rounds // 3:
                    a.send_signal(signal.SIGKILL)
                    a.wait()
                    killed = db.count()
                if k == rounds // 2:
                    a = _start_worker(broker, db_args, group, "kill-a", logs)
                    restarted = db.count()
            wait_for(lambda: db.count() >= len(expected), timeout_s=60, what="all records")
            time.sleep(1.0)  # anything redelivered late would show up as an extra row
            keys = [(v, s) for v, s, _ in db.stored_keys()]
        finally:
            pub.disconnect()
            for p in (a, b):
                p.send_signal(signal.SIGTERM)
            for p in (a, b):
                p.wait(20)
            db.close()
        assert 0 < killed < len(expected) and restarted is not None
        assert len(keys) == len(set(keys))
        assert set(keys) == expected


class FlakyDB(FleetDB):
    """Fails the first `failures` writes, like a database restarting."""

    def __init__(self, engine, failures):
        super().__init__(engine)
        self.failures = failures

    def insert_rows(self, rows, **kw):
        if self.failures > 0:
            self.failures -= 1
            raise OSError("connection refused")
        return super().insert_rows(rows, **kw)


def test_database_errors_are_retried_and_nothing_is_acked_before(broker, tmp_path):
    base = FleetDB.open(str(tmp_path / "f.db"))
    base.register_vehicles(["car-x"])
    db = FlakyDB(base.engine, failures=3)
    worker = MqttIngestWorker(db, settings_for(broker, "t2"), "t2-worker")
    acked_at_count: list[int] = []
    real_acks = worker._send_pubacks

    def spy_acks(mids):
        acked_at_count.extend(base.count() for _ in mids)
        return real_acks(mids)

    worker._send_pubacks = spy_acks
    worker.start()
    pub = publisher(broker)
    try:
        assert worker.subscribed.wait(10)
        recs = [wire("car-x", seq=i, t_s=NOW - 10 + i) for i in range(4)]
        pub.publish("gyrogate/v1/car-x/heading", batch(recs), qos=1).wait_for_publish(5)
        wait_for(lambda: base.count() == 4, what="the records after the database came back")
        wait_for(lambda: len(acked_at_count) == 1, what="the ack")
    finally:
        pub.disconnect()
        worker.stop()
    assert worker.stats.db_errors == 3
    assert acked_at_count == [4]  # acked once, with the rows already committed
    base.close()


def test_retained_status_and_last_will_are_stored(broker, tmp_path):
    db = FleetDB.open(str(tmp_path / "f.db"))
    db.register_vehicles(["car-s"])
    status = {"v": 1, "vehicle": "car-s", "online": True, "t_unix_s": NOW - 30}
    # A gateway online before the worker starts: its retained status arrives on subscribe.
    gw = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
    offline = json.dumps(dict(status, online=False, t_unix_s=NOW - 1))
    gw.will_set("gyrogate/v1/car-s/status", offline, qos=1, retain=True)
    gw.connect(broker.host, broker.port)
    gw.loop_start()
    gw.publish("gyrogate/v1/car-s/status", json.dumps(status), qos=1, retain=True).wait_for_publish(
        5
    )
    worker = MqttIngestWorker(db, settings_for(broker, "t3"), "t3-worker")
    worker.start()
    try:
        wait_for(lambda: [s["online"] for s in db.statuses_since(None)] == [True], what="online")
        gw._sock.close()  # the connection drops without DISCONNECT: the broker sends the will
        gw.loop_stop()
        wait_for(lambda: [s["online"] for s in db.statuses_since(None)] == [False], what="will")
        assert {v["vehicle"]: v["online"] for v in db.vehicles()} == {"car-s": False}
    finally:
        worker.stop()
        with contextlib.suppress(Exception):
            gw.disconnect()
        # Clear the retained message for the other tests on this broker.
        pub = publisher(broker)
        pub.publish("gyrogate/v1/car-s/status", b"", qos=1, retain=True).wait_for_publish(5)
        pub.disconnect()
        db.close()


def publish_all(pub, messages, timeout_s=30.0):
    infos = [pub.publish(topic, payload, qos=1) for topic, payload in messages]
    for info in infos:
        info.wait_for_publish(timeout_s)


def good_messages(vehicle, n_records, per_message=5, t0_s=NOW - 2000, first_seq=0):
    return [
        (f"gyrogate/v1/{vehicle}/heading",
         batch([wire(vehicle, seq=s, t_s=t0_s + s) for s in range(k, k + per_message)]))
        for k in range(first_seq, first_seq + n_records, per_message)
    ]  # fmt: skip


def pg_db_or_skip():
    why = pg_unavailable()
    if why is not None:
        pytest.skip(why)
    return pg_schema()


def test_poison_status_does_not_stop_ingest_of_two_workers(broker):
    """A 70-character vehicle id in a status topic once made both workers fail every commit
    (varchar(64)) and retry forever, holding back every record behind it; retained, it came
    back to a restarted worker, which stuck again."""
    with pg_db_or_skip() as schema:
        db = FleetDB.open(PG_URL, pg_schema=schema)
        db.register_vehicles(["car-p"])
        settings = settings_for(broker, "poison")
        workers = [MqttIngestWorker(db, settings, f"poison-{i}") for i in range(2)]
        for w in workers:
            w.start()
        pub = publisher(broker)
        poison_topic = f"gyrogate/v1/{'x' * 70}/status"
        try:
            for w in workers:
                assert w.subscribed.wait(10)
            poison = {"v": 1, "vehicle": "x" * 70, "online": True, "t_unix_s": NOW}
            pub.publish(poison_topic, json.dumps(poison), qos=1, retain=True).wait_for_publish(5)
            publish_all(pub, good_messages("car-p", 1000))
            wait_for(lambda: db.count() == 1000, timeout_s=30, what="1000 records")
            # The status subscription is not shared: each worker saw the poison once.
            wait_for(
                lambda: sum(w.rejects.totals["bad_vehicle"] for w in workers) == 2,
                what="the poison counted",
            )
            # A restarted worker gets the retained poison again, and keeps storing.
            workers[0].stop()
            workers[0] = MqttIngestWorker(db, settings, "poison-0")
            workers[0].start()
            assert workers[0].subscribed.wait(10)
            wait_for(lambda: workers[0].rejects.totals["bad_vehicle"] == 1, what="poison again")
            publish_all(pub, good_messages("car-p", 100, first_seq=1000))
            wait_for(lambda: db.count() == 1100, timeout_s=30, what="100 more records")
        finally:
            for w in workers:
                w.stop()
            pub.publish(poison_topic, b"", qos=1, retain=True).wait_for_publish(5)
            pub.disconnect()
        assert db.reject_totals() == {"bad_vehicle": 3}
        db.close()


def test_a_record_the_database_refuses_is_counted_acked_and_the_rest_stored(broker, tmp_path):
    """Whatever validation lets through and the database refuses for good (here a real
    trigger) is isolated down to the record: counted, acked, and no retry holds the rest."""
    db = FleetDB.open(str(tmp_path / "f.db"))
    db.register_vehicles(["car-r"])
    with db.engine.begin() as conn:
        conn.exec_driver_sql(
            "CREATE TRIGGER no_7 BEFORE INSERT ON headings WHEN NEW.seq = 7 "
            "BEGIN SELECT RAISE(ABORT, 'seq 7 refused'); END"
        )
    worker = MqttIngestWorker(db, settings_for(broker, "refuse"), "refuse-worker")
    acked: list[int] = []
    real_acks = worker._send_pubacks
    worker._send_pubacks = lambda mids: acked.extend(mids) or real_acks(mids)
    worker.start()
    pub = publisher(broker)
    try:
        assert worker.subscribed.wait(10)
        publish_all(pub, good_messages("car-r", 100))
        wait_for(lambda: db.count() == 99, what="every record but seq 7")
        wait_for(lambda: len(acked) == 20, what="every message acked")
    finally:
        pub.disconnect()
        worker.stop()
    assert sorted(s for _, s, _ in db.stored_keys()) == [s for s in range(100) if s != 7]
    assert worker.rejects.totals == {"unstorable": 1}
    assert db.reject_totals() == {"unstorable": 1}
    db.close()


def test_postgresql_refusals_and_a_lost_connection_through_the_pinned_cursor(broker):
    """The worker's statement goes to psycopg's own cursor: what PostgreSQL refuses for good
    (a check constraint) is still isolated to its record, and a connection killed under the
    worker is still a transient error: retried, nothing lost, nothing acked before."""
    with pg_db_or_skip() as schema:
        app = f"gg-pinned-{schema}"  # to find this test's backends, and only them
        db = FleetDB.open(f"{PG_URL}?application_name={app}", pg_schema=schema)
        db.register_vehicles(["car-q"])
        with db.engine.begin() as conn:
            conn.exec_driver_sql("ALTER TABLE heading_keys ADD CONSTRAINT no_7 CHECK (seq <> 7)")
        worker = MqttIngestWorker(db, settings_for(broker, "pgrefuse"), "pgrefuse-worker")
        worker.start()
        pub = publisher(broker)
        try:
            assert worker.subscribed.wait(10)
            publish_all(pub, good_messages("car-q", 50))
            wait_for(lambda: db.count() == 49, what="every record but seq 7")
            with db.engine.begin() as conn:  # the writer's backend, killed between batches
                killed = conn.exec_driver_sql(
                    "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
                    "WHERE pid <> pg_backend_pid() AND application_name = %(app)s "
                    "AND query LIKE 'WITH r AS MATERIALIZED%%'",
                    {"app": app},
                ).scalar_one()
            assert killed == 1
            publish_all(pub, good_messages("car-q", 50, first_seq=50))
            wait_for(lambda: db.count() == 99, what="the next 50 after the reconnection")
        finally:
            pub.disconnect()
            worker.stop()
        assert sorted(s for _, s, _ in db.stored_keys()) == [s for s in range(100) if s != 7]
        assert worker.rejects.totals == {"unstorable": 1}
        assert worker.stats.db_errors == 1
        db.close()


def test_unregistered_vehicles_are_rejected_and_counted(broker, tmp_path):
    db = FleetDB.open(str(tmp_path / "f.db"))
    db.register_vehicles(["car-ok"])
    worker = MqttIngestWorker(db, settings_for(broker, "ghosts"), "ghosts-worker")
    worker.start()
    pub = publisher(broker)
    xss = "<img src=x onerror=alert(1)>"
    try:
        assert worker.subscribed.wait(10)
        status = {"v": 1, "online": True, "t_unix_s": NOW}
        publish_all(pub, [
            *good_messages("ghost-999", 10),
            ("gyrogate/v1/ghost-999/status", json.dumps(dict(status, vehicle="ghost-999"))),
            (f"gyrogate/v1/{xss}/status", json.dumps(dict(status, vehicle=xss))),
            *good_messages("car-ok", 10),
        ])  # fmt: skip
        wait_for(lambda: db.count() == 10, what="the registered vehicle's records")
        wait_for(lambda: sum(worker.rejects.totals.values()) == 4, what="4 rejects")
    finally:
        pub.disconnect()
        worker.stop()
    assert worker.rejects.totals == {"unknown_vehicle": 3, "bad_vehicle": 1}
    assert {k[0] for k in db.stored_keys()} == {"car-ok"}
    assert [v["vehicle"] for v in db.vehicles()] == ["car-ok"]
    db.close()


def test_auto_register_takes_new_vehicles_when_turned_on(broker, tmp_path):
    db = FleetDB.open(str(tmp_path / "f.db"))
    worker = MqttIngestWorker(db, settings_for(broker, "auto", auto_register=True), "auto-w")
    worker.start()
    pub = publisher(broker)
    try:
        assert worker.subscribed.wait(10)
        publish_all(pub, good_messages("car-new", 10))
        wait_for(lambda: db.count() == 10, what="the new vehicle's records")
    finally:
        pub.disconnect()
        worker.stop()
    assert db.registered(["car-new"]) == {"car-new"}
    assert db.vehicles()[0]["registered"] is True
    db.close()
