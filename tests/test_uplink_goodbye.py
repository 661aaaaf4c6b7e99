"""A clean stop says offline: `gyrogate run --sim` with the MQTT uplink into a real mosquitto,
sent SIGTERM, leaves the retained status `online: false` (the will covers only an unclean
end: a clean DISCONNECT discards it); and when the goodbye gets no PUBACK (a relay drops it),
the daemon ends the connection so that the broker's will says offline instead."""

from __future__ import annotations

import contextlib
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


def stop_once_online(
    tmp_path: Path, broker, port: int, protocol: str, before_stop=lambda: None
) -> tuple[dict, Path]:
    """Run the daemon with the MQTT uplink to 127.0.0.1:port until the broker holds its
    retained online status, then SIGTERM it (after before_stop()); (that status, its log)."""
    data = tmp_path / "data"
    cfg = tmp_path / "sim.toml"
    cfg.write_text(
        "[daemon]\nstatus_interval_s = 0.2\n"
        '[uplink]\nenabled = true\ntransport = "direct"\nprotocol = "mqtt"\n'
        f'[uplink.mqtt]\nhost = "127.0.0.1"\nport = {port}\nprotocol = "{protocol}"\n',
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
        before_stop()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0, log_path.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    return online, log_path


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["5", "3.1.1"])
def test_sigterm_leaves_the_retained_status_offline(tmp_path: Path, protocol: str) -> None:
    with run_broker() as broker:
        online, log_path = stop_once_online(tmp_path, broker, broker.port, protocol)
        after = retained_status(broker.host, broker.port)
        assert after is not None, "no retained status at all"
        assert after["online"] is False, (after, log_path.read_text()[-3000:])
        assert after["t_unix_s"] >= online["t_unix_s"]
    assert "mqtt.offline_published" in log_path.read_text()


class _Relay:
    """A TCP relay between the daemon and the broker that can, on request, drop the
    daemon's PUBLISH packets and every byte from the broker: the goodbye then never gets its
    PUBACK, as on a link that died at the moment of the stop. Other packets (DISCONNECT)
    still pass, so the test sees whether the daemon ends with or without the will."""

    def __init__(self, broker_host: str, broker_port: int) -> None:
        import socket

        self.broker = (broker_host, broker_port)
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.cut = threading.Event()
        self.dropped_publishes = 0
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        accept = threading.Thread(target=self._accept, daemon=True)
        accept.start()

    def _accept(self) -> None:
        import socket

        while not self._stop.is_set():
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.broker)
            for fn in (self._up, self._down):
                t = threading.Thread(target=fn, args=(client, upstream), daemon=True)
                t.start()
                self._threads.append(t)

    @staticmethod
    def _close(*socks) -> None:
        import socket

        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                s.close()

    def _down(self, client, upstream) -> None:
        while True:
            try:
                data = upstream.recv(65536)
            except OSError:
                data = b""
            if not data:
                self._close(client, upstream)
                return
            if not self.cut.is_set():
                with contextlib.suppress(OSError):
                    client.sendall(data)

    def _up(self, client, upstream) -> None:
        buf = b""
        while True:
            try:
                data = client.recv(65536)
            except OSError:
                data = b""
            if not data:
                self._close(client, upstream)
                return
            buf += data
            while True:
                packet = _mqtt_packet(buf)
                if packet is None:
                    break
                buf = buf[len(packet) :]
                if self.cut.is_set() and packet[0] >> 4 == 3:  # PUBLISH
                    self.dropped_publishes += 1
                    continue
                with contextlib.suppress(OSError):
                    upstream.sendall(packet)

    def close(self) -> None:
        self._stop.set()
        self._close(self.listener)


def _mqtt_packet(buf: bytes) -> bytes | None:
    """The first whole MQTT control packet in buf (fixed header + remaining length), or None."""
    if len(buf) < 2:
        return None
    length, shift, i = 0, 0, 1
    while True:
        if i >= len(buf):
            return None
        byte = buf[i]
        length |= (byte & 0x7F) << shift
        i += 1
        if not byte & 0x80:
            break
        shift += 7
    return buf[: i + length] if len(buf) >= i + length else None


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["5", "3.1.1"])
def test_an_unacknowledged_goodbye_still_ends_offline_through_the_will(
    tmp_path: Path, protocol: str
) -> None:
    with run_broker() as broker:
        relay = _Relay(broker.host, broker.port)
        try:
            _, log_path = stop_once_online(
                tmp_path, broker, relay.port, protocol, before_stop=relay.cut.set
            )
        finally:
            relay.close()
        assert relay.dropped_publishes >= 1  # the goodbye did not reach the broker
        after = wait_retained(broker.host, broker.port, online=False, timeout_s=20)
        assert after is not None and after["online"] is False, (after, log_path.read_text())
    assert "mqtt.goodbye_unacknowledged" in log_path.read_text()
