"""Running gpsd and its clients (gpspipe, gpxlogger) from tests: skip when not installed,
always stopped, their output read line by line until a condition holds."""

from __future__ import annotations

import os
import select
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest

NEEDS_GPSD = "needs gpsd: apt-get install gpsd gpsd-clients"


def tool(name: str) -> str:
    """The path of a gpsd program (PATH or /usr/sbin); skips the test when missing."""
    path = shutil.which(name) or shutil.which(name, path="/usr/sbin")
    if path is None:
        pytest.skip(NEEDS_GPSD)
    return path


@contextmanager
def process(args: list[str], **kwargs) -> Iterator[subprocess.Popen]:
    proc = subprocess.Popen(args, **kwargs)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10.0)


def lines_until(
    proc: subprocess.Popen, done: Callable[[list[bytes]], bool], timeout_s: float = 60.0
) -> list[bytes]:
    """Lines of `proc`'s stdout until done(lines so far) holds; AssertionError on timeout."""
    seen: list[bytes] = []
    buf = b""
    deadline = time.monotonic() + timeout_s
    fd = proc.stdout.fileno()
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.5)
        if not ready:
            continue
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        buf += chunk
        *lines, buf = buf.split(b"\n")
        seen.extend(lines)
        if done(seen):
            return seen
    raise AssertionError(f"not seen within {timeout_s:g} s; last lines: {seen[-5:]!r}")
