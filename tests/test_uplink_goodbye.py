"""A clean stop says offline: `gyrogate run --sim` with the MQTT uplink into a real mosquitto,
sent SIGTERM, leaves the retained status `online: false` (the will covers only an unclean
end: a clean DISCONNECT discards it)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from gyrogate.bench.mqtt_broker import run_broker

TOPIC = "gyrogate/v1/car-001/status"


def retained_status(host: str, port: int, timeout_s: float = 10.0) -> dict | None:
    """The retained status a fresh subscriber gets (None: nothing retained)."""
    import paho.mqtt.client as mqtt

    got: list[dict] = []
    done = threading.Event()
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="goodbye-check")

    def on_connect(c, _u, _f, rc, _p):
        if not rc.is_failure:
            c.subscribe(TOPIC, qos=1)

    def on_subscribe(*_a):
        # a retained message comes before the SUBACK's callback returns; give it a moment
        threading.Timer(0.5, done.set).start()

    def on_message(_c, _u, msg):
        if msg.retain:
            got.append(json.loads(msg.payload))
            done.set()

    client.on_connect = on_connect
    client.on_subscribe = on_subscribe
    client.on_message = on_message
    client.connect(host, port)
    client.loop_start()
    try:
        done.wait(timeout_s)
    finally:
        client.loop_stop()
        client.disconnect()
    return got[-1] if got else None


def wait_retained(host: str, port: int, online: bool, timeout_s: float = 40.0) -> dict | None:
    import time

    deadline = time.monotonic() + timeout_s
    status = None
    while time.monotonic() < deadline:
        status = retained_status(host, port)
        if status is not None and status["online"] is online:
            return status
        time.sleep(0.2)
    return status


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["5", "3.1.1"])
def test_sigterm_leaves_the_retained_status_offline(tmp_path: Path, protocol: str) -> None:
    with run_broker() as broker:
        data = tmp_path / "data"
        cfg = tmp_path / "sim.toml"
        cfg.write_text(
            "[daemon]\nstatus_interval_s = 0.2\n"
            '[uplink]\nenabled = true\ntransport = "direct"\nprotocol = "mqtt"\n'
            f'[uplink.mqtt]\nhost = "127.0.0.1"\nport = {broker.port}\nprotocol = "{protocol}"\n',
            encoding="utf-8",
        )
        cmd = [sys.executable, "-m", "gyrogate", "run", "--sim", "paper10", "--quiet"]
        cmd += ["--data-dir", str(data), "--sim-config", str(cfg)]
        log_path = tmp_path / "daemon.log"
        with open(log_path, "w") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        try:
            online = wait_retained(broker.host, broker.port, online=True)
            assert online is not None and online["online"], log_path.read_text()
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(60) == 0, log_path.read_text()[-3000:]
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
        after = retained_status(broker.host, broker.port)
        assert after is not None, "no retained status at all"
        assert after["online"] is False, (after, log_path.read_text()[-3000:])
        assert after["t_unix_s"] >= online["t_unix_s"]
    assert "mqtt.offline_published" in log_path.read_text()
