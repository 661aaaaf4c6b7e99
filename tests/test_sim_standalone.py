"""The device emulators as processes of their own (`python -m gyrogate.sim.gps`, ...): the
first line of output is the pty, the device answers there, Ctrl-C ends it cleanly."""

from __future__ import annotations

import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import serial

from gyrogate.drivers.gps import GpsReceiver
from gyrogate.sim.gps_ubx import mon_ver

TIMEOUT_S = 60.0


@contextmanager
def emulator_process(module: str, *args: str) -> Iterator[tuple[subprocess.Popen, str]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", module, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        ready, _, _ = select.select([proc.stdout], [], [], TIMEOUT_S)
        assert ready, f"{module} printed no pty path"
        port = proc.stdout.readline().decode().strip()
        assert port.startswith("/dev/"), port
        yield proc, port
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(TIMEOUT_S)
        proc.stdout.close()
        proc.stderr.close()


def interrupt(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGINT)
    return proc.wait(TIMEOUT_S)


def read_until(port: serial.Serial, *wanted: bytes, timeout_s: float = TIMEOUT_S) -> bytes:
    got = b""
    deadline = time.monotonic() + timeout_s
    while not any(w in got for w in wanted) and time.monotonic() < deadline:
        got += port.read(256)
    return got


@pytest.mark.parametrize("module", ["gyrogate.sim.gps", "gyrogate.sim.leon_g100"])
def test_help_names_the_options(module):
    out = subprocess.run(
        [sys.executable, "-m", module, "--help"], capture_output=True, timeout=TIMEOUT_S
    )
    assert out.returncode == 0
    assert b"--speed" in out.stdout and b"pseudo-terminal" in out.stdout


def test_gps_emulator_process_serves_fixes_and_ubx_until_ctrl_c():
    with emulator_process("gyrogate.sim.gps", "--scenario", "paper10", "--speed", "5") as (
        proc,
        path,
    ):
        with serial.Serial(path, 9600, timeout=0.1) as port:
            rx = GpsReceiver(port, fix_timeout_s=TIMEOUT_S)
            fix = rx.read_fix()
            assert fix.valid and abs(fix.lat_deg - 42.7) < 0.5
            port.write(bytes.fromhex("b5620a0400000e34"))  # MON-VER poll
            assert mon_ver()[6:18] in read_until(port, mon_ver()[6:18])
        assert interrupt(proc) == 0


def test_leon_emulator_process_answers_at_until_ctrl_c():
    with emulator_process("gyrogate.sim.leon_g100", "--host", "broker=127.0.0.1") as (proc, path):
        with serial.Serial(path, 115200, timeout=0.1) as port:
            deadline = time.monotonic() + TIMEOUT_S
            answer = b""
            while b"OK" not in answer and time.monotonic() < deadline:
                port.write(b"AT\r")  # until the modem has booted
                answer = read_until(port, b"OK", timeout_s=1.0)
            assert b"OK" in answer
            port.write(b"AT+CSQ\r")
            assert b"+CSQ: " in read_until(port, b"OK\r\n", b"ERROR")
        assert interrupt(proc) == 0


def test_a_bad_scenario_is_a_usage_error():
    out = subprocess.run(
        [sys.executable, "-m", "gyrogate.sim.gps", "--scenario", "nowhere"],
        capture_output=True,
        timeout=TIMEOUT_S,
    )
    assert out.returncode == 2 and b"unknown scenario" in out.stderr
