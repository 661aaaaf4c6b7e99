"""Persistent MQTT sessions across `fleet serve` restarts that change the set of workers.

mosquitto keeps queueing a share of every message for a persistent session of the group
even while its client is away; it acknowledged those messages to the gateways already. A
restart with fewer workers (or another client-id prefix) must therefore drain the sessions
it no longer uses, or their messages are lost.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest

from gyrogate.fleet.db import FleetDB

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_broker import running_broker
from _fleet_records import batch, wait_for, wire

VEHICLES = [f"car-{i:02d}" for i in range(10)]


class Stream:
    """A gateway fleet publishing 5-record batches (QoS 1) round-robin until stopped."""

    def __init__(self, broker):
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
        self.client.max_inflight_messages_set(200)
        self.client.connect(broker.host, broker.port)
        self.client.loop_start()
        self.sent: list[tuple[mqtt.MQTTMessageInfo, list[tuple[str, int]]]] = []
        self.records = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        t0 = time.time() - 3600
        while not self._stop.is_set():
            for vid in VEHICLES:
                recs = [wire(vid, seq=seq + i, t_s=t0 + (seq + i) * 0.01) for i in range(5)]
                info = self.client.publish(f"gyrogate/v1/{vid}/heading", batch(recs), qos=1)
                self.sent.append((info, [(vid, r["seq"]) for r in recs]))
                self.records += 5
            seq += 5
            time.sleep(0.02)

    def wait_records(self, more: int) -> None:
        target = self.records + more
        wait_for(lambda: self.records >= target, 60, f"{more} more records published")

    def finish(self) -> set[tuple[str, int]]:
        """Stop; the records the broker acknowledged (the gateways would delete those)."""
        self._stop.set()
        self._thread.join(10)
        for info, _ in self.sent:
            info.wait_for_publish(30)
        self.client.disconnect()
        self.client.loop_stop()
        return {k for info, keys in self.sent if info.is_published() for k in keys}


def serve(broker, db_path, workers, prefix, log_path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "gyrogate", "fleet", "serve", "--db", str(db_path),
           "--mqtt", broker.address, "--group", "restarts", "--http", "",
           "--workers", str(workers), "--client-id", prefix]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log_path.open("ab"))


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0


@pytest.mark.slow
@pytest.mark.parametrize(
    ("first", "second"),
    [((2, "sd"), (1, "sd")), ((1, "sd"), (1, "other"))],
    ids=["fewer-workers", "new-prefix"],
)
def test_a_restart_with_other_workers_loses_nothing(tmp_path, first, second):
    db_path = tmp_path / "fleet.db"
    db = FleetDB.open(str(db_path))
    db.register_vehicles(VEHICLES)
    log_a, log_b = tmp_path / "serve-a.log", tmp_path / "serve-b.log"
    with running_broker() as broker:
        a = serve(broker, db_path, *first, log_a)
        b = None
        try:
            wait_for(lambda: log_a.read_text().count('"subscribed"') == first[0], 60, "run 1 ready")
            stream = Stream(broker)
            wait_for(lambda: db.count() >= 1000, 60, "run 1 storing")
            stop(a)
            stream.wait_records(1000)  # published while no worker runs
            b = serve(broker, db_path, *second, log_b)
            wait_for(lambda: '"subscribed"' in log_b.read_text(), 60, "run 2 ready")
            stream.wait_records(2000)
            expected = stream.finish()
            wait_for(lambda: db.count() >= len(expected), 90, f"{len(expected)} records stored")
            wait_for(lambda: "session drained and closed" in log_b.read_text(), 30, "the drain")
            keys = {(v, s) for v, s, _ in db.stored_keys()}
        finally:
            if a.poll() is None:
                a.kill()
            if b is not None:
                stop(b)
            db.close()
    assert len(expected) >= 4000
    assert expected - keys == set()  # nothing the broker acknowledged is lost


def test_drain_session_empties_a_removed_workers_session(tmp_path, capsys):
    """`fleet drain-session` for a worker unit taken away (workers not run by serve)."""
    from dataclasses import replace

    from gyrogate.cli import main
    from gyrogate.fleet.mqtt_ingest import MqttIngestWorker
    from gyrogate.fleet.settings import FleetSettings

    db_path = tmp_path / "fleet.db"
    db = FleetDB.open(str(db_path))
    db.register_vehicles(VEHICLES)
    with running_broker() as broker:
        settings = replace(FleetSettings(), mqtt=broker.address, group="units")
        kept = MqttIngestWorker(db, settings, "unit-kept")
        gone = MqttIngestWorker(db, settings, "unit-gone")
        for w in (kept, gone):
            w.start()
            assert w.subscribed.wait(10)
        gone.stop()  # its persistent session stays in the group, collecting messages
        stream = Stream(broker)
        stream.wait_records(1000)
        expected = stream.finish()
        try:
            wait_for(lambda: db.count() >= len(expected) // 3, 30, "the kept worker storing")
            assert db.count() < len(expected)  # the rest sits in unit-gone's session
            args = ["--db", str(db_path), "--mqtt", broker.address, "--group", "units"]
            assert main(["fleet", "drain-session", *args, "unit-gone"]) == 0
            assert "unit-gone: drained and closed" in capsys.readouterr().out
            wait_for(lambda: db.count() >= len(expected), 30, "every record")
        finally:
            kept.stop()
    assert {(v, s) for v, s, _ in db.stored_keys()} == expected
    db.close()
