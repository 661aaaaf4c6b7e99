"""A local MQTT broker for tests and benchmarks: mosquitto on a free port of 127.0.0.1 with a
generated configuration, or amqtt when the mosquitto binary is absent.

    with run_broker() as broker: ...   # Broker(host, port, kind)

mosquitto speaks MQTT 5 and 3.1.1; amqtt only 3.1.1 (`broker.mqtt5` tells which).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

MOSQUITTO = "/usr/sbin/mosquitto"


@dataclass(frozen=True)
class Broker:
    host: str
    port: int
    kind: str  # "mosquitto" or "amqtt"

    @property
    def mqtt5(self) -> bool:
        return self.kind == "mosquitto"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"broker exited with {proc.returncode}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        time.sleep(0.05)
    raise RuntimeError(f"broker not listening on {port} after {timeout_s} s")


@contextlib.contextmanager
def run_broker(
    prefer: str = "mosquitto",
    *,
    tls_cert_key: tuple[str, str] | None = None,
    users: dict[str, str] | None = None,
) -> Iterator[Broker]:
    """A broker on a free port; tls_cert_key=(certfile, keyfile) serves TLS, users (name ->
    password) turns anonymous access off. Both need mosquitto."""
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="gyrogate-broker-") as tmp:
        binary = MOSQUITTO if os.path.exists(MOSQUITTO) else shutil.which("mosquitto")
        if prefer == "mosquitto" and binary:
            conf = Path(tmp) / "mosquitto.conf"
            extra = ""
            if tls_cert_key:
                extra += f"certfile {tls_cert_key[0]}\nkeyfile {tls_cert_key[1]}\n"
            if users:
                pw = Path(tmp) / "passwd"
                pw.touch(mode=0o600)
                for name, password in users.items():
                    subprocess.run(
                        ["mosquitto_passwd", "-b", str(pw), name, password],
                        check=True,
                        capture_output=True,
                    )
                extra += f"password_file {pw}\n"
            if extra and os.geteuid() == 0:
                # mosquitto started as root drops to its own user, which cannot read our
                # private temporary files; keep the user that started it.
                extra += "user root\n"
            conf.write_text(
                textwrap.dedent(
                    f"""\
                    listener {port} 127.0.0.1
                    allow_anonymous {"false" if users else "true"}
                    persistence false
                    max_inflight_messages 0
                    max_queued_messages 100000
                    log_dest stderr
                    log_type error
                    """
                )
                + extra
            )
            cmd = [binary, "-c", str(conf)]
            kind = "mosquitto"
        else:
            if tls_cert_key or users:
                raise RuntimeError("TLS and users need mosquitto")
            conf = Path(tmp) / "amqtt.yaml"
            conf.write_text(
                textwrap.dedent(
                    f"""\
                    listeners:
                      default:
                        type: tcp
                        bind: 127.0.0.1:{port}
                    auth:
                      allow-anonymous: true
                    topic-check:
                      enabled: false
                    """
                )
            )
            amqtt = Path(sys.executable).with_name("amqtt")
            cmd = [str(amqtt), "-c", str(conf)]
            kind = "amqtt"
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            _wait_listening(port, proc)
            yield Broker("127.0.0.1", port, kind)
        finally:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
