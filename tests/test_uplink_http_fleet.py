"""The HTTP uplink at parity with MQTT, car and fleet both real: the car's UplinkService (HTTP
publisher, pump, SOCKS5 bridge over the OS network) against the fleet app served by uvicorn
(SQLite). Driving events go first to `POST /api/v1/events` and are stored once even when the
answer is lost on the way back; a command an operator gives reaches an HTTP-only car in an
ingest answer, switches it to live tracking and is acknowledged; an expired or unknown one is
refused, counted and acknowledged as refused."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from gyrogate.bench.uplink_rig import make_record
from gyrogate.daemon.record_policy import RecordSelector
from gyrogate.event_rules import event_message
from gyrogate.fleet.command_store import record_command, vehicle_commands
from gyrogate.fleet.db import FleetDB, _utc
from gyrogate.fleet.events import EventStore
from gyrogate.storage import BlockStore
from gyrogate.storage.event_outbox import EventOutbox
from gyrogate.uplink.service import UplinkService
from gyrogate.uplink.settings import HttpSettings, PumpSettings, UplinkSettings

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_server import operator_headers, running_server
from test_uplink_events import _event
from test_uplink_mqtt import until

TIMEOUT_S = 60.0  # generous: the machine is shared and its clock can stall


class LossyProxy:
    """A TCP relay to the fleet that, once, swallows the answer to a request whose bytes hold
    `drop` and closes the connection: the fleet stored what it was sent, the car never heard.
    Counts the requests it relays by their request line."""

    def __init__(self, target: tuple[str, int], drop: bytes) -> None:
        self.target = target
        self.drop = drop
        self.dropped = 0
        self.requests: list[bytes] = []
        self._lock = threading.Lock()
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    def close(self) -> None:
        self._server.close()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._server.accept()
            except OSError:
                return
            threading.Thread(target=self._relay, args=(client,), daemon=True).start()

    def _relay(self, client: socket.socket) -> None:
        upstream = socket.create_connection(self.target)
        swallow = threading.Event()

        def down() -> None:
            with contextlib.suppress(OSError):
                while data := upstream.recv(65536):
                    if swallow.is_set():
                        break  # the answer is lost: both ends closed
                    client.sendall(data)
            for s in (client, upstream):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()

        threading.Thread(target=down, daemon=True).start()
        with contextlib.suppress(OSError):
            while data := client.recv(65536):
                with self._lock:
                    for line in data.split(b"\r\n"):
                        if line.startswith((b"POST ", b"GET ")):
                            self.requests.append(line.split(b" ")[1])
                    if self.drop in data and not self.dropped:
                        self.dropped += 1
                        swallow.set()
                upstream.sendall(data)


@contextlib.contextmanager
def fleet_server(tmp_path: Path) -> Iterator[tuple[FleetDB, str, str]]:
    """(db, base URL, car-001's token) of a fleet without a broker: HTTP only."""
    db = FleetDB.open(str(tmp_path / "fleet.db"))
    token = db.add_vehicle("car-001")
    with running_server(db) as base:
        yield db, base, token
    db.close()


def car_settings(url: str, token: str) -> UplinkSettings:
    return UplinkSettings(
        transport="direct",
        protocol="http",
        encoding="cbor",
        http=HttpSettings(url=f"{url}/api/v1/records", token=token, timeout_s=20.0),
        pump=PumpSettings(idle_s=0.05, retry_initial_s=0.05, retry_max_s=0.5),
    )


def api(url: str, headers: dict, body: object = None) -> tuple[int, object]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data, {**headers, "Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=20) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"{}")


def test_events_go_first_and_are_stored_once_when_the_answer_is_lost(tmp_path):
    store = BlockStore.open(tmp_path / "gw.db")
    t0 = time.time() - 600.0
    for i in range(20):
        store.add_heading_record(make_record(i, t_unix_s=t0 + i))
    events = EventOutbox.open(tmp_path / "gw.db.edr.sqlite")
    braking = events.add("car-001", _event("braking", 0.62, t0 + 5.0))
    impact = events.add("car-001", _event("impact", 5.0, t0 + 9.0), edr_id=3)
    with fleet_server(tmp_path) as (db, base, token):
        host_port = base.rpartition("//")[2].split(":")
        proxy = LossyProxy((host_port[0], int(host_port[1])), drop=b"POST /api/v1/events")
        settings = car_settings(f"http://127.0.0.1:{proxy.port}", token)

        async def main() -> dict:
            async with UplinkService(store, settings, "car-001", events=events) as up:
                assert await until(
                    lambda: store.outbox_count() == 0 and events.count(include_parked=False) == 0,
                    TIMEOUT_S,
                )
                return up.status()

        try:
            status = asyncio.run(main())
        finally:
            proxy.close()
        rows = EventStore(db.engine).events("car-001")
        track = db.track("car-001", None, None, 100)
        with urllib.request.urlopen(
            urllib.request.Request(
                f"{base}/api/v1/vehicles/car-001/events", headers=operator_headers(db)
            ),
            timeout=20,
        ) as resp:
            listed = json.loads(resp.read())
    store.close()
    # The events' request went first, its answer was lost, it went again: stored once.
    assert proxy.dropped == 1
    assert proxy.requests[:2] == [b"/api/v1/events", b"/api/v1/events"]
    assert b"/api/v1/records" in proxy.requests[2:]
    assert sorted(r["seq"] for r in rows) == [braking, impact]
    by_seq = {r["seq"]: r for r in rows}
    assert by_seq[impact]["kind"] == "impact" and by_seq[impact]["edr_id"] == 3
    assert by_seq[braking]["peak_g"] == 0.62
    assert [e["seq"] for e in listed] == [impact, braking]  # the API, newest first
    assert len(track) == 20
    pump = status["pump"]
    assert pump["events_acked"] == 2 and pump["events_parked"] == 0
    assert events.count() == 0
    events.close()


def test_a_command_reaches_an_http_car_switches_it_to_live_tracking_and_is_acked(tmp_path):
    store = BlockStore.open(tmp_path / "gw.db")
    selector = RecordSelector()  # the daemon's record policy, which the command switches
    with fleet_server(tmp_path) as (db, base, token):
        admin = operator_headers(db, "boss", "admin")
        vehicle_api = f"{base}/api/v1/vehicles/car-001"
        # No broker configured: the command is stored for the HTTP answers.
        status, cmd = api(f"{vehicle_api}/live-tracking", admin, {"minutes": 5})
        assert status == 202, cmd
        assert isinstance(cmd, dict) and cmd["until_unix_s"] > time.time() + 290

        async def main() -> tuple[dict, float]:
            async with UplinkService(store, car_settings(base, token), "car-001") as up:
                up.live_tracking = selector.go_live  # what the daemon sets
                up.offer(store.add_heading_record(make_record(0)))
                assert await until(lambda: up.publisher.status()["acks_sent"] == 1, TIMEOUT_S)
                assert up.pump is not None
                unbatched = up.pump.unbatched_until_unix_s
                # Acknowledged: the later answers no longer carry it.
                for i in range(1, 4):
                    up.offer(store.add_heading_record(make_record(i)))
                assert await until(lambda: store.outbox_count() == 0, TIMEOUT_S)
                return up.publisher.status(), unbatched

        car, unbatched = asyncio.run(main())
        _, rows = api(f"{vehicle_api}/commands", admin)
    store.close()
    assert selector.status()["live_until_unix_s"] == pytest.approx(cmd["until_unix_s"])
    assert unbatched == pytest.approx(cmd["until_unix_s"])  # each record sent at once
    assert car["commands"]["accepted"] == 1 and car["commands"]["refused"] == {}
    assert car["acks_sent"] == 1 and car["acks_pending"] == 0
    assert isinstance(rows, list)
    (row,) = rows
    assert row["id"] == cmd["id"] and row["operator"] == "boss"
    assert row["acknowledged"] and row["accepted"] is True and row["reason"] is None


def test_an_expired_and_an_unknown_command_are_refused_counted_and_acked(tmp_path):
    store = BlockStore.open(tmp_path / "gw.db")
    selector = RecordSelector()
    with fleet_server(tmp_path) as (db, base, token):
        expired = record_command(db, "car-001", 1, "boss", time.time())
        with db.engine.begin() as conn:
            conn.execute(
                vehicle_commands.insert().values(
                    id="reboot-1",
                    vehicle="car-001",
                    kind="reboot",
                    until_unix_s=time.time() + 600,
                    issued_at=_utc(time.time()),
                    operator="boss",
                )
            )

        async def main() -> dict:
            async with UplinkService(store, car_settings(base, token), "car-001") as up:
                up.live_tracking = selector.go_live
                # The car's clock is two minutes ahead of the fleet's: the one-minute
                # command is past for it when it arrives.
                up.publisher.commands.clock = lambda: time.time() + 120.0
                up.offer(store.add_heading_record(make_record(0)))
                assert await until(lambda: up.publisher.status()["acks_sent"] == 2, TIMEOUT_S)
                return up.publisher.status()

        car = asyncio.run(main())
        admin = operator_headers(db, "boss", "admin")
        _, rows = api(f"{base}/api/v1/vehicles/car-001/commands", admin)
    store.close()
    assert car["commands"]["accepted"] == 0
    assert car["commands"]["refused"] == {"expired": 1, "unknown_kind": 1}
    assert selector.status()["live_until_unix_s"] is None  # nothing switched
    assert isinstance(rows, list)
    by_id = {r["id"]: r for r in rows}
    assert by_id[expired["id"]]["acknowledged"] and by_id[expired["id"]]["accepted"] is False
    assert by_id[expired["id"]]["reason"] == "expired"
    assert (by_id["reboot-1"]["accepted"], by_id["reboot-1"]["reason"]) == (False, "unknown_kind")


def test_the_http_ingest_checks_who_sends_events_and_acknowledgements(tmp_path):
    with fleet_server(tmp_path) as (db, base, token):
        other = db.add_vehicle("car-002")
        cmd = record_command(db, "car-001", 5, "boss", time.time())
        ack = {"v": 1, "id": cmd["id"], "vehicle": "car-001", "accepted": True, "reason": None}
        event = event_message("car-001", 1, _event("braking", 0.6, time.time() - 60))
        assert api(f"{base}/api/v1/events", {}, [event])[0] == 401
        assert api(f"{base}/api/v1/command-acks", {}, ack)[0] == 401
        car2 = {"Authorization": f"Bearer {other}"}
        # Another car's token: its acknowledgement of car-001's command is refused.
        status, body = api(f"{base}/api/v1/command-acks", car2, ack)
        assert status == 400, body
        # The answer to car-001's next request still carries the command.
        car1 = {"Authorization": f"Bearer {token}"}
        status, body = api(f"{base}/api/v1/events", car1, [])
        assert status == 200 and isinstance(body, dict)
        assert [c["id"] for c in body["commands"]] == [cmd["id"]]
        assert body["commands"][0] == cmd  # the object of the MQTT command topic
        assert api(f"{base}/api/v1/command-acks", car1, ack) == (200, {"recorded": True})
        status, body = api(f"{base}/api/v1/events", car1, [])
        assert status == 200 and "commands" not in body
        # a malformed array of events is one whole-payload refusal
        assert api(f"{base}/api/v1/events", car1, {"not": "an array"})[0] == 400
        status, body = api(f"{base}/api/v1/events", car1, [event])
        assert (status, body["inserted"]) == (200, 1)  # type: ignore[index]
