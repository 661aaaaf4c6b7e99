"""A private MQTT broker for the fleet tests: mosquitto on a free port, amqtt when it is absent.

Each broker gets a generated configuration in a temporary directory (no persistence, no
authentication, generous in-flight and queue limits so a batching worker is never throttled
by the broker's defaults of 20 in flight and 1000 queued).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

MOSQUITTO = os.environ.get("GYROGATE_MOSQUITTO", "/usr/sbin/mosquitto")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Broker:
    host: str
    port: int
    kind: str  # "mosquitto" or "amqtt"
    process: subprocess.Popen

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"


def _wait_listening(port: int, process: subprocess.Popen, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"broker exited with {process.returncode}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        time.sleep(0.05)
    raise RuntimeError(f"broker not listening on {port} after {timeout_s} s")


@contextlib.contextmanager
def running_broker() -> Iterator[Broker]:
    """A private broker; $GYROGATE_TEST_MQTT=HOST:PORT uses that broker instead (a cluster)."""
    external = os.environ.get("GYROGATE_TEST_MQTT")
    if external:
        host, _, port_text = external.rpartition(":")
        yield Broker(host, int(port_text), "external", None)  # type: ignore[arg-type]
        return
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="gg_fleet_broker_") as tmp:
        if Path(MOSQUITTO).exists():
            conf = Path(tmp) / "mosquitto.conf"
            conf.write_text(
                f"listener {port} 127.0.0.1\n"
                "allow_anonymous true\n"
                "persistence false\n"
                "max_inflight_messages 0\n"
                "max_queued_messages 0\n"
                "log_dest stderr\n"
                "log_type error\n"
            )
            cmd = [MOSQUITTO, "-c", str(conf)]
            kind = "mosquitto"
        elif shutil.which("amqtt") or _has_amqtt():
            conf = Path(tmp) / "amqtt.yaml"
            conf.write_text(
                f"listeners:\n  default:\n    type: tcp\n    bind: 127.0.0.1:{port}\n"
                "auth:\n  allow-anonymous: true\n"
            )
            cmd = [sys.executable, "-m", "amqtt.scripts.broker_script", "-c", str(conf)]
            kind = "amqtt"
        else:
            raise RuntimeError("neither mosquitto nor amqtt is available")
        process = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            _wait_listening(port, process)
            yield Broker("127.0.0.1", port, kind, process)
        finally:
            _stop(process)


def _stop(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(5)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def _has_amqtt() -> bool:
    try:
        import amqtt  # noqa: F401
    except ImportError:
        return False
    return True


@contextlib.contextmanager
def configured_broker(
    conf_dir: Path, port: int, *, tls_port: int | None = None
) -> Iterator[Broker]:
    """mosquitto with the configuration snippets of `conf_dir` (as `gyrogate fleet
    broker-config` writes them, listeners included) under a minimal main configuration."""
    with tempfile.TemporaryDirectory(prefix="gg_fleet_broker_") as tmp:
        conf = Path(tmp) / "mosquitto.conf"
        # mosquitto started as root drops to its own user, which cannot read our 0640 files.
        user = "user root\n" if os.geteuid() == 0 else ""
        conf.write_text(
            "persistence false\nlog_dest stderr\nlog_type error\nlog_type warning\n"
            f"{user}include_dir {conf_dir}\n"
        )
        process = subprocess.Popen(
            [MOSQUITTO, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        try:
            _wait_listening(port, process)
            if tls_port is not None:
                _wait_listening(tls_port, process)
            yield Broker("127.0.0.1", port, "mosquitto", process)
        finally:
            _stop(process)
