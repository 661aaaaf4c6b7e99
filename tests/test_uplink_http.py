"""HTTP publishers against a real http.server: JSON batches (2xx acks, 4xx parks, 5xx
retries) and Traccar's OsmAnd protocol, through the SOCKS5 bridge and directly."""

from __future__ import annotations

import asyncio
import http.server
import json
import threading
import urllib.parse
from typing import ClassVar

import pytest

from gyrogate.bench.uplink_rig import make_record
from gyrogate.storage import BlockStore
from gyrogate.uplink.http import KNOTS_PER_MPS, HttpPublisher, TraccarPublisher, osmand_query
from gyrogate.uplink.pump import Pump
from gyrogate.uplink.settings import HttpSettings, PumpSettings
from gyrogate.uplink.socks5 import DirectConnector, Socks5Server
from gyrogate.uplink.wire import PublishError, PublishRejected, decode_batch


class Fleet(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    # class-level script, reset per test
    statuses: ClassVar[list[int]] = []
    bodies: ClassVar[list[bytes]] = []
    queries: ClassVar[list[dict]] = []
    known_devices: ClassVar[set[str]] = {"car-001"}

    def do_POST(self) -> None:
        length = int(self.headers.get("Content-Length", 0))
        body = self.rfile.read(length)
        parts = urllib.parse.urlsplit(self.path)
        if parts.path.startswith("/osmand"):
            q = dict(urllib.parse.parse_qsl(parts.query))
            status = 200 if q.get("id") in self.known_devices else 400
            if status == 200:
                Fleet.queries.append(q)
        else:
            status = Fleet.statuses.pop(0) if Fleet.statuses else 200
            if 200 <= status < 300:
                Fleet.bodies.append(body)
        self.send_response(status)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, *args) -> None:
        pass


@pytest.fixture
def fleet():
    Fleet.statuses, Fleet.bodies, Fleet.queries = [], [], []
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Fleet)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server.server_address[1]
    server.shutdown()
    server.server_close()


SETTINGS = PumpSettings(idle_s=0.02, retry_initial_s=0.02, retry_max_s=0.1)


async def pump_until_empty(store, publisher, timeout_s: float = 10.0) -> Pump:
    pump = Pump(store, publisher, SETTINGS)
    task = asyncio.create_task(pump.run())
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while store.outbox_count(include_parked=False) and loop.time() < deadline:
        await asyncio.sleep(0.02)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    return pump


def test_json_batches_through_the_socks_bridge_retried_on_5xx(tmp_path, fleet):
    Fleet.statuses = [503, 500]
    with BlockStore.open(tmp_path / "gw.db") as store:
        stored = [store.add_heading_record(make_record(i)) for i in range(12)]

        async def main() -> Pump:
            async with Socks5Server(DirectConnector()) as socks:
                pub = HttpPublisher(
                    "car-001",
                    HttpSettings(url=f"http://localhost:{fleet}/ingest", timeout_s=5),
                    socks_port=socks.port,
                )
                pump = await pump_until_empty(store, pub)
                assert socks.stats.accepted >= 1
                return pump

        pump = asyncio.run(main())
        assert store.outbox_count() == 0
        got = [rec for body in Fleet.bodies for rec in decode_batch(body)]
        assert got == [r.to_wire() for r in stored]
        assert pump.stats.batches_failed == 2


def test_4xx_is_parked_not_retried_forever(tmp_path, fleet):
    Fleet.statuses = [422]
    with BlockStore.open(tmp_path / "gw.db") as store:
        for i in range(3):
            store.add_heading_record(make_record(i))
        pub = HttpPublisher(
            "car-001", HttpSettings(url=f"http://127.0.0.1:{fleet}/ingest", timeout_s=5)
        )
        pump = asyncio.run(pump_until_empty(store, pub))
        assert pump.stats.records_parked == 3
        assert store.outbox_count(include_parked=True) == 3
        assert all(
            e.parked and "422" in e.last_error for e in store.outbox_peek(include_parked=True)
        )
        assert Fleet.bodies == []


def test_publisher_errors_are_typed(fleet):
    pub = HttpPublisher("car-001", HttpSettings(url=f"http://127.0.0.1:{fleet}/x", timeout_s=5))
    Fleet.statuses = [404]
    with pytest.raises(PublishRejected):
        asyncio.run(pub.send([], b"[]"))
    Fleet.statuses = [429]
    with pytest.raises(PublishError):
        asyncio.run(pub.send([], b"[]"))
    dead = HttpPublisher("car-001", HttpSettings(url="http://127.0.0.1:9/x", timeout_s=1))
    with pytest.raises(PublishError):
        asyncio.run(dead.send([], b"[]"))


class CommandingFleet(http.server.BaseHTTPRequestHandler):
    """Answers every records request with one command; refuses the first acknowledgement
    (503), takes the next; counts what it got by path."""

    protocol_version = "HTTP/1.1"
    command: ClassVar[dict] = {}
    acks: ClassVar[list[dict]] = []
    paths: ClassVar[list[str]] = []
    ack_statuses: ClassVar[list[int]] = []

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        CommandingFleet.paths.append(self.path)
        if self.path.endswith("/command-acks"):
            status = CommandingFleet.ack_statuses.pop(0) if CommandingFleet.ack_statuses else 200
            if status == 200:
                CommandingFleet.acks.append(json.loads(body))
            answer = b'{"recorded": true}'
        else:
            status = 200
            answer = json.dumps({"accepted": 1, "commands": [CommandingFleet.command]}).encode()
        self.send_response(status)
        self.send_header("Content-Length", str(len(answer)))
        self.end_headers()
        self.wfile.write(answer)

    def log_message(self, *args) -> None:
        pass


def test_an_acknowledgement_that_failed_goes_before_the_next_request(tmp_path):
    import time

    CommandingFleet.command = {"v": 1, "id": "c-7", "vehicle": "car-001"}
    CommandingFleet.command.update(kind="live_tracking", until_unix_s=time.time() + 300)
    CommandingFleet.acks, CommandingFleet.paths, CommandingFleet.ack_statuses = [], [], [503]
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), CommandingFleet)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    port = server.server_address[1]
    lives: list[float] = []
    pub = HttpPublisher(
        "car-001", HttpSettings(url=f"http://127.0.0.1:{port}/api/v1/records", timeout_s=5)
    )
    pub.commands.on_live_tracking = lives.append

    async def main() -> None:
        await pub.send([], b"[]")  # the command comes, its acknowledgement is refused
        assert pub.status()["acks_pending"] == 1
        await pub.send([], b"[]")  # the same command again: acknowledged, not applied twice

    try:
        asyncio.run(main())
    finally:
        server.shutdown()
        server.server_close()
    assert len(lives) == 1 and pub.status()["commands"]["accepted"] == 1
    assert [a["id"] for a in CommandingFleet.acks] == ["c-7"]
    assert CommandingFleet.paths == [
        "/api/v1/records",
        "/api/v1/command-acks",  # 503: kept
        "/api/v1/command-acks",  # before the next request
        "/api/v1/records",
    ]
    st = pub.status()
    assert (st["acks_sent"], st["acks_pending"]) == (1, 0)


def test_traccar_osmand_carries_heading_and_attributes(tmp_path, fleet):
    with BlockStore.open(tmp_path / "gw.db") as store:
        stored = [store.add_heading_record(make_record(i)) for i in range(3)]
        pub = TraccarPublisher(
            "car-001", HttpSettings(traccar_url=f"http://127.0.0.1:{fleet}/osmand", timeout_s=5)
        )
        asyncio.run(pump_until_empty(store, pub))
        assert store.outbox_count() == 0
    assert len(Fleet.queries) == 3
    q, r = Fleet.queries[0], stored[0]
    assert q["id"] == "car-001"
    assert float(q["lat"]) == pytest.approx(r.lat_deg, abs=1e-7)
    assert float(q["bearing"]) == pytest.approx(r.heading_deg, abs=0.005)
    assert float(q["speed"]) == pytest.approx(r.speed_mps * KNOTS_PER_MPS, abs=0.005)
    assert float(q["timestamp"]) == pytest.approx(r.t_unix_s, abs=1e-3)
    assert float(q["pitch"]) == pytest.approx(r.pitch_deg, abs=0.005)
    assert float(q["roll"]) == pytest.approx(r.roll_deg, abs=0.005)
    assert float(q["bias_z"]) == pytest.approx(r.gyro_bias_dps[2], abs=1e-5)
    assert int(q["seq"]) == r.seq


def test_traccar_unknown_device_is_parked(tmp_path, fleet):
    with BlockStore.open(tmp_path / "gw.db") as store:
        store.add_heading_record(make_record(0, vehicle="stranger"))
        pub = TraccarPublisher(
            "stranger", HttpSettings(traccar_url=f"http://127.0.0.1:{fleet}/osmand", timeout_s=5)
        )
        pump = asyncio.run(pump_until_empty(store, pub))
        assert pump.stats.records_parked == 1


def test_osmand_query_leaves_out_unknown_values():
    import dataclasses
    import math

    r = dataclasses.replace(make_record(1), lat_deg=math.nan, lon_deg=math.nan, seq=7)
    q = dict(urllib.parse.parse_qsl(osmand_query("car-001", r)))
    assert "lat" not in q and "lon" not in q
    assert q["seq"] == "7" and q["gps_ok"] in ("true", "false")
    assert json.dumps(q)  # plain strings only
