"""HTTP ingest, query API, OpenAPI and the live stream of the fleet app."""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from gyrogate.fleet.app import create_app
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.settings import FleetSettings

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_records import batch, wire
from _fleet_server import operator_headers, read_events_from, running_server

NOW = float(int(time.time()))


@pytest.fixture
def db(tmp_path):
    fleet = FleetDB.open(str(tmp_path / "fleet.db"))
    yield fleet
    fleet.close()


@pytest.fixture
def client(db):
    settings = replace(FleetSettings(), max_payload_bytes=64 * 1024)
    return TestClient(create_app(db, settings), headers=operator_headers(db))


def post(client, token, body, **headers):
    h = {"Content-Type": "application/json", **headers}
    if token is not None:
        h["Authorization"] = f"Bearer {token}"
    return client.post("/api/v1/records", content=body, headers=h)


def test_ingest_with_token_then_query(client, db):
    token = db.add_vehicle("car-001")
    recs = [wire(seq=i, t_s=NOW - 60 + i) for i in range(10)]
    r = post(client, token, batch(recs))
    assert r.status_code == 200, r.text
    assert r.json() == {"accepted": 10, "inserted": 10, "duplicates": 0, "rejected": []}
    # Committed before the answer: readable at once.
    assert db.count() == 10
    again = post(client, token, batch(recs[5:]))
    assert again.json()["duplicates"] == 5 and again.json()["inserted"] == 0

    vehicles = client.get("/api/v1/vehicles").json()
    assert [v["vehicle"] for v in vehicles] == ["car-001"] and vehicles[0]["registered"]
    latest = client.get("/api/v1/vehicles/car-001/latest").json()
    assert latest["seq"] == 9 and latest["heading_deg"] == 88.5 and "ingested_at" in latest
    track = client.get(
        "/api/v1/vehicles/car-001/track",
        params={"start": wire(t_s=NOW - 58)["t"], "end": str(NOW - 55)},
    ).json()
    assert [p["seq"] for p in track] == [2, 3, 4]
    assert track[0] == recs[2]
    assert client.get("/api/v1/vehicles/car-404/latest").status_code == 404
    assert client.get("/api/v1/vehicles/car-001/track", params={"start": "soon"}).status_code == 422


def test_tokens_are_checked(client, db):
    token = db.add_vehicle("car-001")
    other = db.add_vehicle("car-002")
    body = batch([wire(seq=1, t_s=NOW)])
    assert post(client, None, body).status_code == 401
    assert post(client, token + "x", body).status_code == 401
    assert post(client, "car-003.whatever", body).status_code == 401
    # car-002's token cannot post car-001's records.
    r = post(client, other, body)
    assert r.status_code == 422
    assert r.json()["rejected"][0]["reason"] == "vehicle_mismatch"
    assert db.count() == 0


def test_bad_payloads_get_their_status_and_are_counted(client, db):
    token = db.add_vehicle("car-001")
    assert post(client, token, b"{nope").status_code == 400
    assert post(client, token, b"17").status_code == 400
    assert post(client, token, b"[" + b" " * 70_000 + b"]").status_code == 413
    mixed = batch([wire(seq=1, t_s=NOW), wire(seq=2, t_s=NOW, heading_deg=400)])
    r = post(client, token, mixed)
    assert r.status_code == 200
    assert r.json()["accepted"] == 1
    assert r.json()["rejected"] == [
        {"index": 1, "reason": "out_of_range", "detail": "heading_deg=400.0 not in [0.0, 360.0)"}
    ]
    counter = client.app.state.rejects
    assert counter.totals == {"bad_json": 1, "bad_envelope": 1, "oversize": 1, "out_of_range": 1}


def test_answer_is_503_when_the_database_fails(db):
    token = db.add_vehicle("car-001")

    class Broken(FleetDB):
        def insert_rows(self, rows, **kw):
            raise RuntimeError("disk on fire")

    client = TestClient(create_app(Broken(db.engine)))
    assert post(client, token, batch([wire(seq=1, t_s=NOW)])).status_code == 503


def test_openapi_describes_the_api(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for p in (
        "/api/v1/records",
        "/api/v1/events",
        "/api/v1/command-acks",
        "/api/v1/vehicles",
        "/api/v1/vehicles/{vehicle}/latest",
        "/api/v1/vehicles/{vehicle}/track",
        "/api/v1/stream",
        "/live",
    ):
        assert p in paths
    assert "Heading" in spec["components"]["schemas"]
    assert "requestBody" in paths["/api/v1/records"]["post"]


def test_live_page_loads_only_its_own_files_and_the_tile_server(client):
    response = client.get("/live")
    html = response.text
    assert 'EventSource("/api/v1/stream")' in html
    assert '<script src="/static/leaflet/leaflet.js">' in html
    assert '<link rel="stylesheet" href="/static/leaflet/leaflet.css">' in html
    # The one external origin is the tile server (its template sits in the page's config).
    assert html.count("https://") == 1
    assert '"tile_url": "https://tile.openstreetmap.org/{z}/{x}/{y}.png"' in html
    assert "http://" not in html.replace("http://www.w3.org/2000/svg", "")
    csp = response.headers["content-security-policy"]
    directives = dict(d.strip().split(" ", 1) for d in csp.split(";"))
    assert directives["default-src"] == "'none'"
    assert directives["img-src"] == "'self' data: https://tile.openstreetmap.org"
    assert directives["connect-src"] == "'self'"
    nonce = directives["script-src"].split("'nonce-")[1].rstrip("'")
    assert f'<script nonce="{nonce}">' in html
    assert nonce not in client.get("/live").text  # a new one each time


def test_leaflet_is_served_without_a_credential_and_the_page_is_not(db):
    anonymous = TestClient(create_app(db, FleetSettings()), follow_redirects=False)
    js = anonymous.get("/static/leaflet/leaflet.js")
    assert js.status_code == 200 and js.text.lstrip().startswith("/* @preserve")
    assert anonymous.get("/static/leaflet/images/layers.png").status_code == 200
    assert anonymous.get("/static/leaflet/LICENSE").status_code == 200
    assert anonymous.get("/static/leaflet/../app.py").status_code == 404
    assert anonymous.get("/live").status_code == 303
    assert anonymous.get("/api/v1/vehicles/car-001/track").status_code == 401


def test_vehicle_page_needs_a_session_and_a_vehicle_id(client, db):
    anonymous = TestClient(create_app(db, FleetSettings()), follow_redirects=False)
    r = anonymous.get("/vehicle/car-001")
    assert r.status_code == 303 and r.headers["location"] == "/login?next=/vehicle/car-001"
    page = client.get("/vehicle/car-001")
    assert page.status_code == 200 and "<h1>car-001</h1>" in page.text
    assert "script-src 'self' 'nonce-" in page.headers["content-security-policy"]
    assert '"vehicle": "car-001"' in page.text
    assert client.get("/vehicle/no%20such%20car").status_code == 422


def test_tile_url_setting_is_checked():
    from gyrogate.fleet.live import content_security_policy
    from gyrogate.fleet.settings import tile_url_problem

    assert tile_url_problem("https://tiles.example.net/{z}/{x}/{y}.png") is None
    assert "needs {y}" in tile_url_problem("https://tiles.example.net/{z}/{x}.png")
    assert "http" in tile_url_problem("ftp://tiles.example.net/{z}/{x}/{y}.png")
    assert "host" in tile_url_problem("https://{s}.tiles.example.net/{z}/{x}/{y}.png")
    custom = FleetSettings(tile_url="http://127.0.0.1:8081/{z}/{x}/{y}.png")
    assert "img-src 'self' data: http://127.0.0.1:8081;" in content_security_policy(custom, "n")


def test_stream_sends_a_snapshot_then_new_states(db):
    db.insert_rows([])  # nothing: a no-op
    token = db.add_vehicle("car-001")
    settings = replace(FleetSettings(), live_poll_s=0.1)
    with running_server(db, settings) as base, httpx.Client(base_url=base, timeout=10) as http:
        http.post(
            "/api/v1/records",
            content=batch([wire(seq=1, t_s=NOW - 5)]),
            headers={"Authorization": f"Bearer {token}"},
        ).raise_for_status()
        with http.stream("GET", "/api/v1/stream", headers=operator_headers(db)) as response:
            assert response.headers["content-type"].startswith("text/event-stream")
            lines = response.iter_lines()
            (snapshot,) = read_events_from(lines, 1)
            assert snapshot["event"] == "snapshot"
            assert [s["seq"] for s in snapshot["data"]["states"]] == [1]
            http.post(
                "/api/v1/records",
                content=batch([wire(seq=2, t_s=NOW - 4, heading_deg=200.0)]),
                headers={"Authorization": f"Bearer {token}"},
            ).raise_for_status()
            (state,) = read_events_from(lines, 1)
            assert state["event"] == "state"
            assert state["data"]["seq"] == 2 and state["data"]["heading_deg"] == 200.0


def test_a_huge_integer_rejects_its_record_not_the_batch(client, db):
    token = db.add_vehicle("car-001")
    texts = [json.dumps(wire(seq=i, t_s=NOW - 10 + i)) for i in range(4)]
    # 10**400 is valid JSON, beyond any double.
    texts[2] = texts[2].replace('"speed_mps": 12.5', '"speed_mps": 1' + "0" * 400)
    assert "0" * 400 in texts[2]
    r = post(client, token, ("[" + ",".join(texts) + "]").encode())
    assert r.status_code == 200, r.text
    assert r.json()["accepted"] == 3 and db.count() == 3
    assert [(x["index"], x["reason"]) for x in r.json()["rejected"]] == [(2, "out_of_range")]


@pytest.mark.parametrize("start", ["nan", "inf", "-inf", "1e20", "-1", "NaN"])
def test_track_refuses_times_no_timestamp_holds(client, db, start):
    r = client.get("/api/v1/vehicles/car-001/track", params={"start": start})
    assert r.status_code == 422, r.text
    r = client.get("/api/v1/vehicles/car-001/track", params={"end": start})
    assert r.status_code == 422, r.text


def test_http_rejects_are_counted_in_the_rejects_table(db):
    token = db.add_vehicle("car-001")
    settings = replace(FleetSettings(), reject_flush_s=0.1)
    with running_server(db, settings) as base, httpx.Client(base_url=base, timeout=10) as http:
        auth = {"Authorization": f"Bearer {token}"}
        assert http.post("/api/v1/records", content=b"{nope", headers=auth).status_code == 400
        mixed = batch([wire(seq=1, t_s=NOW), wire(seq=2, t_s=NOW, lat=99.0)])
        assert http.post("/api/v1/records", content=mixed, headers=auth).status_code == 200
        deadline = time.monotonic() + 15
        while db.reject_totals() != {"bad_json": 1, "out_of_range": 1}:
            assert time.monotonic() < deadline, db.reject_totals()
            time.sleep(0.05)
        totals = http.get("/api/v1/rejects", headers=operator_headers(db)).json()["totals"]
        assert totals == {"bad_json": 1, "out_of_range": 1}


def test_a_record_the_database_refuses_is_rejected_alone(client, db):
    token = db.add_vehicle("car-001")
    with db.engine.begin() as conn:
        conn.exec_driver_sql(
            "CREATE TRIGGER no_2 BEFORE INSERT ON headings WHEN NEW.seq = 2 "
            "BEGIN SELECT RAISE(ABORT, 'seq 2 refused'); END"
        )
    r = post(client, token, batch([wire(seq=i, t_s=NOW - 10 + i) for i in range(4)]))
    assert r.status_code == 200, r.text
    assert r.json()["accepted"] == 3 and r.json()["inserted"] == 3
    assert [(x["index"], x["reason"]) for x in r.json()["rejected"]] == [(2, "unstorable")]
    only = post(client, token, batch([wire(seq=2, t_s=NOW - 8)]))
    assert only.status_code == 422 and only.json()["rejected"][0]["reason"] == "unstorable"


def test_a_flood_of_bad_tokens_costs_a_bounded_number_of_hashes(db, monkeypatch):
    """300 concurrent requests with distinct wrong secrets of a registered vehicle: each was
    an scrypt hash and together they starved the API."""
    import asyncio

    import gyrogate.fleet.db as fleet_db

    hashes = []
    real_hash = fleet_db.hash_token
    monkeypatch.setattr(
        fleet_db, "hash_token", lambda s, salt: hashes.append(1) or real_hash(s, salt)
    )
    token = db.add_vehicle("car-001")
    settings = FleetSettings()
    body = batch([wire(seq=1, t_s=NOW)])
    operator = operator_headers(db)

    async def flood(base):
        limits = httpx.Limits(max_connections=400)
        async with httpx.AsyncClient(base_url=base, timeout=120, limits=limits) as http:
            good = await http.post("/api/v1/records", content=body,
                                   headers={"Authorization": f"Bearer {token}"})  # fmt: skip
            assert good.status_code == 200
            bad = [
                http.post("/api/v1/records", content=body,
                          headers={"Authorization": f"Bearer car-001.wrong{i:04d}"})
                for i in range(300)
            ]  # fmt: skip
            answers = await asyncio.gather(*bad, http.get("/api/v1/vehicles", headers=operator))
            again = await http.post("/api/v1/records", content=body,
                                    headers={"Authorization": f"Bearer {token}"})  # fmt: skip
            return answers, again

    with running_server(db, settings) as base:
        hashes.clear()
        started_s = time.monotonic()
        answers, again = asyncio.run(flood(base))
        flood_s = time.monotonic() - started_s
    statuses = [r.status_code for r in answers[:-1]]
    assert set(statuses) <= {401, 429} and statuses.count(429) > 0
    assert answers[-1].status_code == 200  # the query API answered through the flood
    assert again.status_code == 200  # a verified token is still taken (from the cache)
    # Hashing slots + queue + the burst of one address, what its bucket refilled while the
    # flood lasted (more on a slow machine), and the good token's first check: a bound, not
    # one hash per request.
    bound = settings.auth_hash_concurrency + settings.auth_queue_max + settings.auth_failures_burst
    bound += math.ceil(flood_s * settings.auth_failures_per_min / 60.0) + 1
    assert len(hashes) <= bound, len(hashes)


def test_failure_limiter_refills_at_its_rate():
    from gyrogate.fleet.http_ingest import FailureLimiter

    now = [0.0]
    limiter = FailureLimiter(per_min=60.0, burst=3, max_clients=2, clock=lambda: now[0])
    for _ in range(3):
        assert limiter.allowed("10.0.0.1")
        limiter.failed("10.0.0.1")
    assert not limiter.allowed("10.0.0.1") and limiter.allowed("10.0.0.2")
    now[0] = 1.0  # 60 a minute: one more a second
    assert limiter.allowed("10.0.0.1")
    limiter.failed("10.0.0.1")
    assert not limiter.allowed("10.0.0.1")


def _closed_by_server(sock, timeout_s: float) -> bool:
    """Keep sending a header byte now and then, as a slow client does, until the server
    closes the connection (True) or timeout_s passes (False)."""
    import select

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        readable, _, _ = select.select([sock], [], [], 0.3)
        try:
            if readable and sock.recv(4096) == b"":
                return True
            sock.send(b"x")
        except OSError:  # reset or broken pipe: closed
            return True
    return False


def test_slow_headers_and_slow_bodies_are_cut_off(db):
    import socket

    settings = replace(FleetSettings(), http_header_timeout_s=1.0, http_body_timeout_s=1.0)
    with running_server(db, settings) as base:
        port = int(base.rsplit(":", 1)[1])
        slow = []
        for _ in range(20):
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ")
            slow.append(s)
        try:
            assert all(_closed_by_server(s, 30.0) for s in slow)
        finally:
            for s in slow:
                s.close()
        # A keep-alive connection: after a first answer the next headers have a deadline too.
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            assert s.recv(4096).startswith(b"HTTP/1.1 200")
            s.sendall(b"GET /healthz HTTP/1.1\r\n")
            assert _closed_by_server(s, 30.0)
        # A body that stops coming: 408.
        token = db.add_vehicle("car-001")
        with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
            s.sendall(
                f"POST /api/v1/records HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\n"
                "Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n[{".encode()
            )
            assert s.recv(4096).startswith(b"HTTP/1.1 408")
        # Ordinary requests are untouched.
        assert httpx.get(f"{base}/healthz", timeout=10).status_code == 200
