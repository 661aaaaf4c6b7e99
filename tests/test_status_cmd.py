"""`gyrogate status` against a real daemon process and a real pipe: "not running" once the
daemon is gone, a heading never shown as 360.0, readable uplink figures, no traceback when
the reader closes the pipe, and a status file never seen half-written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from gyrogate.commands.status import format_status
from gyrogate.daemon.status import read_status, status_line, write_status
from tests._daemon_proc import start_daemon, stop, wait_status

STATUS = [sys.executable, "-m", "gyrogate", "status"]


def _status_cmd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*STATUS, *args], capture_output=True, text=True, timeout=60)


@pytest.mark.slow
def test_status_says_not_running_once_the_daemon_is_gone(tmp_path: Path) -> None:
    data = tmp_path / "data"
    proc = start_daemon(data)
    try:
        wait_status(proc, data, lambda s: s["ready"], timeout_s=60)
        live = _status_cmd("--data-dir", str(data))
        assert live.returncode == 0, live.stderr
        assert "not running" not in live.stdout and "ready True" in live.stdout
        assert json.loads(_status_cmd("--data-dir", str(data), "--json").stdout)["running"]
    finally:
        assert stop(proc) == 0
    gone = _status_cmd("--data-dir", str(data))
    assert gone.returncode == 0, gone.stderr
    assert f"not running (pid {proc.pid} is gone)" in gone.stdout
    assert "ready True" not in gone.stdout
    as_json = json.loads(_status_cmd("--data-dir", str(data), "--json").stdout)
    assert as_json["running"] is False and as_json["pid"] == proc.pid


def _minimal(**estimate) -> dict:
    return {
        "mode": "sim",
        "pid": os.getpid(),
        "storage": {},
        "estimate": estimate,
        "acquisition": {},
        "updated_unix_s": 0.0,
    }


@pytest.mark.parametrize(("heading", "shown"), [(359.96, "0.0"), (359.94, "359.9"), (0.04, "0.0")])
def test_a_heading_is_rounded_then_wrapped(heading: float, shown: str) -> None:
    s = _minimal(heading_deg=heading)
    assert f"heading {shown} deg" in format_status(s, now_unix_s=0.0)
    assert f"heading {shown}," in status_line(s)
    assert "360.0" not in format_status(s, now_unix_s=0.0) + status_line(s)


def test_uplink_figures_are_words_not_cut_json() -> None:
    s = _minimal()
    pump = {
        "records_acked": 1234,
        "in_flight_records": 3,
        "records_resent": 2,
        "records_parked": 1,
        "last_error": None,
        **{f"some_counter_{i}": i for i in range(20)},
    }
    s["uplink"] = {"enabled": True, "transport": "direct", "protocol": "mqtt", "pump": pump}
    s["outbox"] = {
        "backlog": 5,
        "parked": 1,
        "parked_reasons": [
            {"reason": "bad_vehicle: vehicle 'car 1' is not a valid id", "records": 1}
        ],
    }
    text = format_status(s, now_unix_s=0.0)
    assert "pump acked 1234, in flight 3, resent 2, parked 1" in text
    assert '"' not in text.split("pump", 1)[1].splitlines()[0]  # no JSON fragment
    assert "1 parked (refused, kept: 1 x bad_vehicle: vehicle 'car 1' is not a valid id)" in text


def test_refused_commands_and_the_record_policy_are_in_the_text() -> None:
    s = _minimal()
    commands = {
        "accepted": 1,
        "refused": {"expired": 2, "unknown_kind": 1},
        "last_refused": "expired: until_unix_s=5 is past (now 9)",
        "live_until_unix_s": 3600.0,
    }
    s["uplink"] = {
        "enabled": True,
        "transport": "modem",
        "protocol": "mqtt",
        "publisher": {"commands": commands},
    }
    policy = {"policy": "tracker", "candidates": 600, "saved": 140, "reasons": {"angle": 90}}
    s["outbox"] = {"backlog": 0, "policy": policy}
    text = format_status(s, now_unix_s=0.0)
    assert "commands 1 accepted, 3 refused (expired 2, unknown_kind 1)" in text
    assert "last refused: expired: until_unix_s=5 is past" in text
    assert "live tracking until 01:00:00 UTC" in text
    assert "records policy tracker: 140 saved of 600 candidates (angle 90)" in text


def test_records_waiting_to_be_stored_are_in_the_text() -> None:
    # (A corrupt database set aside and a refused estimator state come as `errors` lines.)
    s = _minimal()
    s["outbox"] = {"backlog": 7, "records_waiting": 3, "records_lost": 0}
    text = format_status(s, now_unix_s=0.0)
    assert "outbox backlog 7 records, 3 waiting to be stored, 0 lost" in text


def test_a_closed_pipe_is_no_traceback(tmp_path: Path) -> None:
    write_status(tmp_path, {**_minimal(), "blob": "x" * 100_000})
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before the first byte, as `head -c 10` can be
    try:
        proc = subprocess.run(
            [*STATUS, "--run-dir", str(tmp_path), "--json"],
            stdout=write_end,
            stderr=subprocess.PIPE,
            text=True,
            timeout=60,
        )
    finally:
        os.close(write_end)
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
    assert "Exception ignored" not in proc.stderr
    assert proc.returncode == 141


def test_writers_in_two_threads_never_show_a_reader_half_a_status(tmp_path: Path) -> None:
    # The daemon can have a status write still in its thread when the final one starts.
    stop_flag = threading.Event()
    bad: list[str] = []

    def writer(tag: str) -> None:
        n = 0
        while not stop_flag.is_set():
            try:
                write_status(tmp_path, {"tag": tag, "n": n, "blob": tag * 200_000})
            except OSError as exc:  # e.g. the other writer renamed "our" temporary file
                bad.append(f"writer {tag}: {exc!r}")
                return
            n += 1

    def reader() -> None:
        for _ in range(2000):
            if bad:
                return
            try:
                read_status(tmp_path)
            except FileNotFoundError:
                continue
            except json.JSONDecodeError as exc:
                bad.append(str(exc))
                return

    threads = [threading.Thread(target=writer, args=(t,)) for t in "ab"]
    for t in threads:
        t.start()
    try:
        reader()
    finally:
        stop_flag.set()
        for t in threads:
            t.join(30)
    assert not bad, bad[:1]
    assert not list(tmp_path.glob(".*tmp"))


@pytest.mark.slow
def test_gps_input_the_driver_dropped_is_counted_in_status(tmp_path: Path) -> None:
    """Bad checksums injected on the GPS's UART: the receiver drops those sentences and status
    (status.json and the text) says how many."""
    data = tmp_path / "data"
    proc = start_daemon(data, "--speed", "10", "--gps-fault", "5:bad_checksum:3")
    try:
        st = wait_status(
            proc,
            data,
            lambda s: ((s.get("gps") or {}).get("receiver") or {}).get("bad_checksums", 0) >= 3,
            timeout_s=90.0,
        )
        text = _status_cmd("--data-dir", str(data)).stdout
    finally:
        assert stop(proc) == 0
    assert st["gps"]["receiver"]["bad_checksums"] >= 3
    assert "dropped:" in text and "bad checksums" in text


def test_the_edr_upload_and_its_acknowledgements_are_in_the_text() -> None:
    s = _minimal()
    edr = {"windows_pending": 2, "windows_awaiting_ack": 1, "chunks_sent": 20,
           "chunks_total": 32, "summaries_acked": 2, "failed": 1,
           "blocks_corrupt": 1}  # fmt: skip
    commands = {"accepted": 3, "edr_acks": 3, "refused": {"unknown_edr": 1}}
    s["uplink"] = {
        "enabled": True,
        "transport": "modem",
        "protocol": "mqtt",
        "pump": {"records_acked": 5, "edr": edr},
        "publisher": {"commands": commands},
    }
    text = format_status(s, now_unix_s=0.0)
    assert "edr upload 2 windows pending (1 awaiting the fleet's ack), chunks sent 20/32" in text
    assert "failed 1" in text
    assert "corrupt blocks 1 (sent as gaps)" in text
    assert "commands 3 accepted, 1 refused (unknown_edr 1), edr windows acknowledged 3" in text
