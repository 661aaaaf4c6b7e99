"""Helpers for the daemon tests that run `gyrogate run --sim` as a real process."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

FAST_CONFIG = """
[daemon]
status_interval_s = 0.2
state_save_interval_s = 2.0
"""

# These tests follow the record flow at its full rate: every 1 Hz candidate is saved.
EVERY_RECORD = """
[records]
policy = "every_second"
"""


def write_config(directory: Path, extra: str = "", daemon_extra: str = "") -> Path:
    path = directory / "sim.toml"
    path.write_text(FAST_CONFIG + daemon_extra + EVERY_RECORD + extra, encoding="utf-8")
    return path


def start_daemon(
    data_dir: Path, *args: str, env: dict[str, str] | None = None, config: Path | None = None
) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "gyrogate", "run", "--sim", "paper10"]
    cmd += ["--data-dir", str(data_dir), "--quiet", "--start-s", "30"]
    if config is None:
        data_dir.mkdir(parents=True, exist_ok=True)
        config = write_config(data_dir.parent if data_dir.parent.exists() else data_dir)
    cmd += ["--sim-config", str(config), *args]
    full_env = {**os.environ, **(env or {})}
    log = open(data_dir.parent / f"{data_dir.name}.log", "ab")  # noqa: SIM115
    try:
        return subprocess.Popen(cmd, env=full_env, stdout=log, stderr=subprocess.STDOUT)
    finally:
        log.close()


def read_status(data_dir: Path) -> dict[str, Any] | None:
    try:
        return json.loads((data_dir / "status.json").read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def wait_status(
    proc: subprocess.Popen, data_dir: Path, pred, timeout_s: float = 20.0
) -> dict[str, Any]:
    """Poll status.json (of this process) until pred(status) holds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = read_status(data_dir)
        if s is not None and s.get("pid") == proc.pid and pred(s):
            return s
        if proc.poll() is not None:
            raise AssertionError(f"daemon exited with {proc.returncode} before {pred}")
        time.sleep(0.05)
    raise AssertionError(f"status never satisfied {pred} within {timeout_s} s: {s}")


def stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
        raise


def log_text(data_dir: Path) -> str:
    path = data_dir.parent / f"{data_dir.name}.log"
    return path.read_text(encoding="utf-8", errors="replace") if path.exists() else ""
