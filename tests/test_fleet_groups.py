"""Per-group visibility over real HTTP: an operator sees only the vehicles of his groups."""

from __future__ import annotations

import io
import sys
import time
from dataclasses import replace
from pathlib import Path

import httpx
import pytest

from gyrogate.cli import main
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.operators import add_token
from gyrogate.fleet.settings import FleetSettings

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_records import batch, wire
from _fleet_server import read_events_from, running_server

NOW = float(int(time.time()))
PASSWORD = "correct horse battery staple"


def cli(monkeypatch, *args: str) -> int:
    monkeypatch.setattr("sys.stdin", io.StringIO(PASSWORD + "\n"))
    return main(["fleet", *args])


@pytest.fixture
def fleet(tmp_path, monkeypatch, capsys):
    """north: operator ann, vehicle car-n; south: operator sam, vehicle car-s; root: admin."""
    path = str(tmp_path / "fleet.db")
    tokens = {}
    for vehicle, group in (("car-n", "north"), ("car-s", "south")):
        assert cli(monkeypatch, "add-vehicle", "--db", path, vehicle, "--group", group) == 0
        tokens[vehicle] = capsys.readouterr().out.strip()
    assert cli(monkeypatch, "add-operator", "--db", path, "ann", "--group", "north") == 0
    assert cli(monkeypatch, "add-operator", "--db", path, "sam", "--group", "south") == 0
    assert cli(monkeypatch, "add-operator", "--db", path, "root", "--role", "admin") == 0
    assert cli(monkeypatch, "add-operator", "--db", path, "nobody") == 0
    capsys.readouterr()
    db = FleetDB.open(path)
    yield db, path, tokens
    db.close()


def bearer(db: FleetDB, name: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {add_token(db, name)}"}


def post(http: httpx.Client, token: str, records: list[dict]) -> None:
    http.post(
        "/api/v1/records", content=batch(records), headers={"Authorization": f"Bearer {token}"}
    ).raise_for_status()


def test_group_commands_list_the_members(fleet, monkeypatch, capsys):
    _, path, _ = fleet
    assert cli(monkeypatch, "group", "list", "--db", path) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == ["north: operators ann; vehicles car-n", "south: operators sam; vehicles car-s"]
    assert cli(monkeypatch, "group", "add", "--db", path, "south", "--operator", "ghost") == 2
    assert "no operator ghost" in capsys.readouterr().err
    assert cli(monkeypatch, "group", "add", "--db", path, "bad/name", "--vehicle", "car-n") == 2
    assert cli(monkeypatch, "group", "add", "--db", path, "south", "--operator", "ann") == 0
    assert cli(monkeypatch, "group", "remove", "--db", path, "north", "--operator", "ann") == 0
    assert cli(monkeypatch, "group", "list", "--db", path) == 0
    assert "south: operators ann sam; vehicles car-s" in capsys.readouterr().out


def test_an_operator_sees_only_the_vehicles_of_his_groups(fleet):
    db, _, tokens = fleet
    ann, root, nobody = bearer(db, "ann"), bearer(db, "root"), bearer(db, "nobody")
    with running_server(db) as base, httpx.Client(base_url=base, timeout=10) as http:
        post(http, tokens["car-n"], [wire("car-n", seq=1, t_s=NOW - 5)])
        post(http, tokens["car-s"], [wire("car-s", seq=1, t_s=NOW - 5)])
        listed = http.get("/api/v1/vehicles", headers=ann).json()
        assert [v["vehicle"] for v in listed] == ["car-n"]
        assert http.get("/api/v1/vehicles/car-n/latest", headers=ann).status_code == 200
        assert http.get("/api/v1/vehicles/car-n/events", headers=ann).status_code == 200
        for path in (
            "/api/v1/vehicles/car-s/latest",
            "/api/v1/vehicles/car-s/track",
            "/api/v1/vehicles/car-s/events",
        ):
            r = http.get(path, headers=ann)
            assert r.status_code == 404 and "car-s" in r.text, path
            # Answered as a vehicle that does not exist at all.
            assert http.get(path.replace("car-s", "car-x"), headers=ann).status_code == 404
        assert http.get("/vehicle/car-s", headers=ann).status_code == 404
        assert http.get("/vehicle/car-n", headers=ann).status_code == 200
        # The admin sees every vehicle; an operator in no group, once groups exist, none.
        assert [v["vehicle"] for v in http.get("/api/v1/vehicles", headers=root).json()] == [
            "car-n",
            "car-s",
        ]
        assert http.get("/api/v1/vehicles/car-s/track", headers=root).status_code == 200
        assert http.get("/api/v1/vehicles", headers=nobody).json() == []
        assert http.get("/api/v1/vehicles/car-n/latest", headers=nobody).status_code == 404


def test_the_stream_carries_only_the_operators_vehicles(fleet):
    db, _, tokens = fleet
    settings = replace(FleetSettings(), live_poll_s=0.1)
    with running_server(db, settings) as base, httpx.Client(base_url=base, timeout=10) as http:
        post(http, tokens["car-n"], [wire("car-n", seq=1, t_s=NOW - 5)])
        post(http, tokens["car-s"], [wire("car-s", seq=1, t_s=NOW - 5)])
        db.upsert_statuses([("car-n", True, NOW - 5), ("car-s", True, NOW - 5)])
        with http.stream("GET", "/api/v1/stream", headers=bearer(db, "ann")) as response:
            lines = response.iter_lines()
            (snapshot,) = read_events_from(lines, 1)
            assert snapshot["event"] == "snapshot"
            assert [s["vehicle"] for s in snapshot["data"]["states"]] == ["car-n"]
            assert [s["vehicle"] for s in snapshot["data"]["statuses"]] == ["car-n"]
            # car-s first: had it been streamed, it would come before car-n's.
            post(http, tokens["car-s"], [wire("car-s", seq=2, t_s=NOW - 4)])
            time.sleep(0.5)  # several polls of the stream, not a timing assertion
            post(http, tokens["car-n"], [wire("car-n", seq=2, t_s=NOW - 4)])
            (event,) = read_events_from(lines, 1)
            while event["event"] == "heartbeat":
                (event,) = read_events_from(lines, 1)
            assert event["event"] == "state" and event["data"]["vehicle"] == "car-n"
            assert event["data"]["seq"] == 2


def test_rejects_count_only_the_operators_vehicles(fleet):
    db, _, _ = fleet
    db.add_reject_counts({("out_of_range", "car-n"): 2, ("bad_json", "car-s"): 5})
    with running_server(db) as base, httpx.Client(base_url=base, timeout=10) as http:
        ann = http.get("/api/v1/rejects", headers=bearer(db, "ann")).json()["totals"]
        root = http.get("/api/v1/rejects", headers=bearer(db, "root")).json()["totals"]
    assert ann == {"out_of_range": 2}
    assert root == {"out_of_range": 2, "bad_json": 5}
