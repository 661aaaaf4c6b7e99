"""`gyrogate fleet add-vehicle` and `gyrogate fleet serve` as a user runs them."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import paho.mqtt.client as mqtt
import pytest

from gyrogate.cli import main
from gyrogate.fleet.db import FleetDB

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_broker import running_broker
from _fleet_records import batch, wire
from _fleet_server import operator_headers

NOW = float(int(time.time()))


def test_add_vehicle_prints_a_working_token_once(tmp_path, capsys):
    db = str(tmp_path / "fleet.db")
    assert main(["fleet", "add-vehicle", "--db", db, "car-007"]) == 0
    token = capsys.readouterr().out.strip()
    assert token.startswith("car-007.") and len(token) > 40
    from gyrogate.fleet.db import FleetDB

    fleet = FleetDB.open(db)
    assert fleet.verify_token(token) == "car-007"
    fleet.close()
    assert main(["fleet", "add-vehicle", "--db", db, "bad/id"]) == 2


def test_fleet_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit):
        main(["fleet", "--help"])
    out = capsys.readouterr().out
    for cmd in ("serve", "worker", "add-vehicle", "retention"):
        assert cmd in out


@pytest.mark.slow
def test_serve_ingests_mqtt_and_http_and_stops_on_sigterm(tmp_path):
    db = str(tmp_path / "fleet.db")
    assert main(["fleet", "add-vehicle", "--db", db, "car-h"]) == 0
    assert main(["fleet", "add-vehicle", "--db", db, "car-m"]) == 0  # MQTT only: token unused
    operator_db = FleetDB.open(db)
    auth = operator_headers(operator_db)  # the query API needs an operator credential
    operator_db.close()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with running_broker() as broker:
        cmd = [sys.executable, "-m", "gyrogate", "fleet", "serve", "--db", db,
               "--mqtt", broker.address, "--group", "cli", "--http", f"127.0.0.1:{port}",
               "--workers", "2", "--client-id", "cli-test"]  # fmt: skip
        log = (tmp_path / "serve.log").open("wb")
        proc = subprocess.Popen(cmd, stderr=log)
        base = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 30
            while True:
                try:
                    if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                assert time.monotonic() < deadline, (tmp_path / "serve.log").read_text()
                time.sleep(0.2)
            # the worker processes connect and subscribe (each logs it)
            deadline = time.monotonic() + 60
            while (tmp_path / "serve.log").read_text().count('"event": "subscribed"') < 2:
                assert time.monotonic() < deadline, (tmp_path / "serve.log").read_text()
                time.sleep(0.2)
            pub = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
            pub.connect(broker.host, broker.port)
            pub.loop_start()
            for k in range(10):
                recs = [wire("car-m", seq=k * 3 + i, t_s=NOW - 60 + k * 3 + i) for i in range(3)]
                pub.publish("gyrogate/v1/car-m/heading", batch(recs), qos=1).wait_for_publish(5)
            deadline = time.monotonic() + 20
            while True:
                track = httpx.get(f"{base}/api/v1/vehicles/car-m/track", headers=auth).json()
                if len(track) == 30 or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            assert [r["seq"] for r in track] == list(range(30))

            # A worker killed outright is restarted by serve under its client id.
            children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
            workers = [int(c) for c in children if "spawn_main" in _cmdline(c)]
            assert len(workers) == 2
            os.kill(workers[0], signal.SIGKILL)
            pub.reconnect()
            for k in range(10, 20):
                recs = [wire("car-m", seq=k * 3 + i, t_s=NOW - 60 + k * 3 + i) for i in range(3)]
                pub.publish("gyrogate/v1/car-m/heading", batch(recs), qos=1).wait_for_publish(5)
            pub.disconnect()
            deadline = time.monotonic() + 30
            while True:
                track = httpx.get(f"{base}/api/v1/vehicles/car-m/track", headers=auth).json()
                if len(track) == 60 or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            assert [r["seq"] for r in track] == list(range(60))
            vehicles = {
                v["vehicle"] for v in httpx.get(f"{base}/api/v1/vehicles", headers=auth).json()
            }
            assert vehicles == {"car-h", "car-m"}
        finally:
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(30) == 0
            log.close()
        # The workers stopped with the server (they log their totals when they do).
        text = (tmp_path / "serve.log").read_text()
        assert text.count('"worker stopped"') == 2, text[-2000:]
        assert text.count("worker died; restarting") == 1


def _cmdline(pid: str) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return ""


def test_add_vehicle_refuses_a_registered_id_unless_rotate(tmp_path, capsys):
    db = str(tmp_path / "fleet.db")
    assert main(["fleet", "add-vehicle", "--db", db, "car-007"]) == 0
    first = capsys.readouterr().out.strip()
    assert main(["fleet", "add-vehicle", "--db", db, "car-007"]) == 2
    out = capsys.readouterr()
    assert out.out == "" and "registered already" in out.err
    assert main(["fleet", "add-vehicle", "--db", db, "car-007", "--rotate"]) == 0
    second = capsys.readouterr().out.strip()
    from gyrogate.fleet.db import FleetDB

    fleet = FleetDB.open(db)
    assert fleet.verify_token(second) == "car-007" and fleet.verify_token(first) is None
    fleet.close()


def _start_failure(tmp_path, *args) -> str:
    """stderr of a `fleet serve` that must fail at start with exit 2 and one line."""
    cmd = [sys.executable, "-m", "gyrogate", "fleet", "serve", "--mqtt", "", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and "http listening" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.slow
def test_start_up_failures_are_one_line_and_exit_2(tmp_path):
    from _fleet_records import PG_URL, pg_unavailable

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        line = _start_failure(tmp_path, "--db", "f.db", "--http", f"127.0.0.1:{port}")
        assert f"127.0.0.1:{port}" in line and "in use" in line
    line = _start_failure(tmp_path, "--db", "postgres://fleet:s3cret@127.0.0.1/fleet")
    assert "unsupported URL" in line and "s3cret" not in line
    line = _start_failure(tmp_path, "--db", "postgresql+psycopg://fleet:s3cret@127.0.0.1:1/x")
    assert "unavailable" in line and "s3cret" not in line
    if pg_unavailable() is None:
        line = _start_failure(tmp_path, "--db", PG_URL, "--pg-schema", "gg_no_such_schema")
        assert "gg_no_such_schema" in line


def test_every_fleet_command_names_a_bad_database_in_one_line(tmp_path, capsys):
    bad = "postgresql+psycopg://fleet:s3cret@127.0.0.1:1/x"
    for cmd in (
        ["worker", "--mqtt", "127.0.0.1:1883"],
        ["add-vehicle", "car-001"],
        ["retention"],
        ["drain-session", "--mqtt", "127.0.0.1:1883", "old-0"],
    ):
        assert main(["fleet", *cmd, "--db", bad]) == 2, cmd
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "unavailable" in err[0] and "s3cret" not in err[0], err
    assert main(["fleet", "worker", "--mqtt", "host:notaport", "--db", "f.db"]) == 2
    assert "not HOST:PORT" in capsys.readouterr().err


ROOT = Path(__file__).resolve().parent.parent


def test_the_shipped_fleet_configuration_is_the_documented_example():
    from gyrogate.fleet.settings import example_fleet_toml

    shipped = (ROOT / "systemd" / "fleet.example.toml").read_text()
    assert shipped == example_fleet_toml(), "regenerate: gyrogate fleet config example > ..."


def test_the_fleet_has_a_configuration_file_of_its_own(tmp_path, capsys):
    db = tmp_path / "own.db"
    conf = tmp_path / "fleet.toml"
    conf.write_text(f'db_url = "{db}"\nworkers = 3\n')
    assert main(["fleet", "config", "check", str(conf)]) == 0
    out = capsys.readouterr().out
    assert "workers = 3" in out and f"{conf}: ok" in out
    assert main(["fleet", "add-vehicle", "--config", str(conf), "car-own"]) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err
    fleet = FleetDB.open(str(db))
    assert fleet.registered(["car-own"]) == {"car-own"}
    fleet.close()


def test_a_copy_of_the_gateways_configuration_is_refused(tmp_path, capsys):
    from gyrogate.commands.config_cmd import example_toml

    conf = tmp_path / "gateway.toml"
    conf.write_text('db_url = "x.db"\nbatch_max_records = 0\n[vehicle]\nid = "car-1"\n')
    assert main(["fleet", "config", "check", str(conf)]) == 2
    out = capsys.readouterr().out
    assert "batch_max_records" in out and "vehicle: unknown key" in out
    # The old form, a [fleet] table in the gateway's format: loads, with a warning.
    old = tmp_path / "old.toml"
    old.write_text(example_toml().replace('db_url = "fleet.db"', f'db_url = "{tmp_path / "o.db"}"'))
    assert main(["fleet", "add-vehicle", "--config", str(old), "car-old"]) == 0
    captured = capsys.readouterr()
    assert "[fleet] table" in captured.err and "deprecated" in captured.err
    fleet = FleetDB.open(str(tmp_path / "o.db"))
    assert fleet.registered(["car-old"]) == {"car-old"}
    fleet.close()
