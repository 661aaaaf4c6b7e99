"""The daemon's log under systemd: each event to journald natively, one field per key, read
back here by a socket that speaks the receiving side of journald's protocol."""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys

import structlog

from gyrogate.log import JournalRenderer, journal_datagram, journal_fields


def parse_datagram(data: bytes) -> dict[str, str]:
    """journald's reading of a native datagram (the inverse of journal_datagram)."""
    out: dict[str, str] = {}
    i = 0
    while i < len(data):
        nl = data.index(b"\n", i)
        line = data[i:nl]
        if b"=" in line:
            key, _, value = line.partition(b"=")
            i = nl + 1
        else:
            key = line
            (size,) = struct.unpack("<Q", data[nl + 1 : nl + 9])
            value = data[nl + 9 : nl + 9 + size]
            assert data[nl + 9 + size : nl + 10 + size] == b"\n"
            i = nl + 10 + size
        out[key.decode()] = value.decode()
    return out


def test_an_event_becomes_journal_fields():
    fields = dict(
        journal_fields({"event": "daemon.ready", "level": "warning", "rate_hz": 240.0, "imu": "ok"})
    )
    assert fields["GYROGATE_EVENT"] == "daemon.ready"
    assert fields["PRIORITY"] == "4"
    assert fields["GYROGATE_RATE_HZ"] == "240.0"
    assert fields["GYROGATE_IMU"] == "ok"
    assert fields["MESSAGE"] == "daemon.ready rate_hz=240.0 imu=ok"
    assert fields["SYSLOG_IDENTIFIER"] == "gyrogate"


def test_a_multiline_value_survives_the_binary_form():
    text = "Traceback (most recent call last):\n  File ...\nValueError: x"
    fields = [("MESSAGE", "boom"), ("GYROGATE_EXCEPTION", text), ("GYROGATE_N", "3")]
    assert parse_datagram(journal_datagram(fields)) == dict(fields)


def test_the_renderer_sends_to_the_socket_and_falls_back_without_one(tmp_path):
    path = str(tmp_path / "journal.sock")
    journald = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    journald.bind(path)
    journald.settimeout(10)
    try:
        renderer = JournalRenderer(fallback=structlog.processors.JSONRenderer(), address=path)
        try:
            renderer(None, "info", {"event": "uplink.sent", "level": "info", "records": 12})
            raised = False
        except structlog.DropEvent:
            raised = True
        assert raised  # sent: nothing left for stderr
        got = parse_datagram(journald.recv(65536))
        assert got["GYROGATE_EVENT"] == "uplink.sent" and got["GYROGATE_RECORDS"] == "12"
    finally:
        journald.close()
    missing = JournalRenderer(
        fallback=structlog.processors.JSONRenderer(), address=str(tmp_path / "none")
    )
    line = missing(None, "info", {"event": "x", "level": "info"})
    assert '"event": "x"' in line


_CHILD = """
import os, sys
st = os.fstat(2)
if sys.argv[1] == "journal":
    os.environ["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
from gyrogate.log import configure_logging, stderr_is_journal
print(stderr_is_journal())
"""


def test_the_journal_is_chosen_only_when_stderr_is_the_journal_stream():
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    for mode, expected in (("journal", "True"), ("pipe", "False")):
        out = subprocess.run(
            [sys.executable, "-c", _CHILD, mode],
            capture_output=True,
            text=True,
            env=env,
            timeout=60,
        )
        assert out.stdout.strip() == expected, out.stderr
