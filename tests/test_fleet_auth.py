"""Operators authenticate: every endpoint but /healthz and the vehicles' ingest needs a
credential (a bearer token for the API, a session from the login page for the live page)."""

from __future__ import annotations

import io
import sys
from dataclasses import replace
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from gyrogate.cli import main
from gyrogate.fleet.app import create_app
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.operators import add_operator, add_token
from gyrogate.fleet.settings import FleetSettings
from gyrogate.fleet.web_auth import SESSION_COOKIE

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_records import batch, wire
from _fleet_server import running_server

PASSWORD = "correct horse battery staple"
ORIGIN = {"Origin": "http://testserver"}
DATA_ENDPOINTS = [
    "/api/v1/vehicles",
    "/api/v1/vehicles/car-001/latest",
    "/api/v1/vehicles/car-001/track",
    "/api/v1/vehicles/car-001/events",
    "/api/v1/rejects",
    "/api/v1/stream",
    "/api/v1/operators",
    "/openapi.json",
]


@pytest.fixture
def db(tmp_path):
    fleet = FleetDB.open(str(tmp_path / "fleet.db"))
    add_operator(fleet, "alice", PASSWORD)
    add_operator(fleet, "root", PASSWORD + "!", "admin")
    yield fleet
    fleet.close()


@pytest.fixture
def client(db):
    return TestClient(create_app(db), follow_redirects=False)


def login(client, name="alice", password=PASSWORD, **headers):
    form = {"name": name, "password": password, "next": "/live"}
    return client.post("/login", data=form, headers={**ORIGIN, **headers})


def test_anonymous_requests_get_401_or_the_login_page(client, db):
    for path in DATA_ENDPOINTS:
        r = client.get(path)
        assert r.status_code == 401, path
        assert r.headers["www-authenticate"] == "Bearer"
    r = client.get("/live")
    assert r.status_code == 303 and r.headers["location"] == "/login?next=/live"
    assert client.get("/docs").status_code == 404  # not served at all
    assert client.get("/healthz").status_code == 200
    # the vehicles' ingest keeps its own tokens
    token = db.add_vehicle("car-001")
    r = client.post(
        "/api/v1/records",
        content=batch([wire(seq=1)]),
        headers={"Authorization": f"Bearer {token}"},
    )
    assert r.status_code == 200


def test_a_bearer_token_works_and_others_do_not(client, db):
    token = add_token(db, "alice")
    ok = {"Authorization": f"Bearer {token}"}
    for path in ["/api/v1/vehicles", "/api/v1/rejects", "/openapi.json"]:
        assert client.get(path, headers=ok).status_code == 200, path
    assert client.get("/live", headers=ok).status_code == 200
    spec = client.get("/openapi.json", headers=ok).json()
    assert "HTTPBearer" in spec["components"]["securitySchemes"]
    vehicle_token = db.add_vehicle("car-009")
    for bad in [token + "x", token[:-1], vehicle_token, "gyo..", "gyo.abc", ""]:
        r = client.get("/api/v1/vehicles", headers={"Authorization": f"Bearer {bad}"})
        assert r.status_code == 401, bad
    # read-only: no admin endpoint
    assert client.get("/api/v1/operators", headers=ok).status_code == 403
    admin = {"Authorization": f"Bearer {add_token(db, 'root')}"}
    operators = client.get("/api/v1/operators", headers=admin).json()
    assert {o["name"]: o["tokens"] for o in operators} == {"alice": 1, "root": 1}


def test_login_sets_a_strict_httponly_cookie_and_logout_needs_the_csrf_token(client, db):
    r = login(client)
    assert r.status_code == 303 and r.headers["location"] == "/live"
    cookie = r.headers["set-cookie"]
    assert f"{SESSION_COOKIE}=" in cookie and "HttpOnly" in cookie
    assert "SameSite=strict" in cookie and "Secure" not in cookie  # plain HTTP here
    session_id = r.cookies[SESSION_COOKIE]
    stored = b"".join(p.read_bytes() for p in Path(db.engine.url.database).parent.glob("fleet.db*"))
    assert session_id.encode() not in stored  # only its hash is
    page = client.get("/live")
    assert page.status_code == 200 and "alice" in page.text
    assert client.get("/api/v1/vehicles").status_code == 200
    csrf = page.text.split('name="csrf"\nvalue="', 1)[1].split('"', 1)[0]
    # no or a wrong CSRF token, or another origin: the session stays
    assert client.post("/logout", data={}, headers=ORIGIN).status_code == 403
    assert client.post("/logout", data={"csrf": "x"}, headers=ORIGIN).status_code == 403
    evil = {"Origin": "https://evil.example"}
    assert client.post("/logout", data={"csrf": csrf}, headers=evil).status_code == 403
    assert client.get("/api/v1/vehicles").status_code == 200
    r = client.post("/logout", data={"csrf": csrf}, headers=ORIGIN)
    assert r.status_code == 303 and r.headers["location"] == "/login"
    client.cookies.set(SESSION_COOKIE, session_id)  # the old cookie, replayed
    assert client.get("/api/v1/vehicles").status_code == 401


def test_wrong_passwords_are_refused_and_rate_limited(db):
    settings = replace(FleetSettings(), login_failures_per_min=0.1, login_failures_burst=3)
    client = TestClient(create_app(db, settings), follow_redirects=False)
    assert login(client, "nobody", PASSWORD).status_code == 401
    assert login(client, password="wrong").status_code == 401
    assert "wrong operator name or password" in login(client, password="wrong").text
    assert SESSION_COOKIE not in client.cookies
    r = login(client)  # the right password, but after the burst of failures
    assert r.status_code == 429 and int(r.headers["retry-after"]) > 0
    assert SESSION_COOKIE not in client.cookies


def test_login_from_another_origin_is_refused(client):
    assert login(client, Origin="https://evil.example").status_code == 403
    assert login(client, Origin="null").status_code == 403
    r = client.post(
        "/login",
        data={"name": "alice", "password": PASSWORD},
        headers={"Sec-Fetch-Site": "cross-site"},
    )
    assert r.status_code == 403


def test_next_goes_only_to_this_server(client):
    form = {"name": "alice", "password": PASSWORD, "next": "//evil.example/x"}
    r = client.post("/login", data=form, headers=ORIGIN)
    assert r.status_code == 303 and r.headers["location"] == "/live"


def test_cli_creates_operators_and_tokens(tmp_path, capsys, monkeypatch):
    url = str(tmp_path / "fleet.db")
    monkeypatch.setattr("sys.stdin", io.StringIO(PASSWORD + "\n"))
    assert main(["fleet", "add-operator", "bob", "--role", "admin", "--db", url]) == 0
    monkeypatch.setattr("sys.stdin", io.StringIO(PASSWORD + "\n"))
    assert main(["fleet", "add-operator", "bob", "--db", url]) == 2  # exists
    monkeypatch.setattr("sys.stdin", io.StringIO("short\n"))
    assert main(["fleet", "add-operator", "carol", "--db", url]) == 2
    capsys.readouterr()
    assert main(["fleet", "add-operator-token", "bob", "--db", url]) == 0
    token = capsys.readouterr().out.strip()
    assert main(["fleet", "add-operator-token", "nobody", "--db", url]) == 2
    db = FleetDB.open(url)
    try:
        client = TestClient(create_app(db))
        r = client.get("/api/v1/operators", headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 200 and r.json()[0]["role"] == "admin"
        assert token not in Path(url).read_bytes().decode("latin-1")
    finally:
        db.close()


def test_a_new_password_ends_sessions_and_an_open_stream_ends_with_its_session(db, monkeypatch):
    monkeypatch.setattr("gyrogate.fleet.app.STREAM_RECHECK_S", 0.2)
    settings = replace(FleetSettings(), live_poll_s=0.05)
    with running_server(db, settings) as base, httpx.Client(base_url=base, timeout=30) as http:
        form = {"name": "alice", "password": PASSWORD}
        assert http.post("/login", data=form, headers={"Origin": base}).status_code == 303
        assert http.get("/api/v1/vehicles").status_code == 200
        with http.stream("GET", "/api/v1/stream") as stream:
            assert stream.status_code == 200
            lines = stream.iter_lines()
            assert next(lines).startswith("event: snapshot")
            add_operator(db, "alice", PASSWORD + "2", rotate=True)
            # the server ends the stream; iterating to the end must terminate
            rest = list(lines)
            assert not any(line.startswith("event: state") for line in rest)
        assert http.get("/api/v1/vehicles").status_code == 401
