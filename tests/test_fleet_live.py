"""The live page in a real headless Chromium, driven through chromedriver (W3C WebDriver),
reached through the login page as an operator does; its map's tiles come from a tile server
the test runs on loopback (one generated PNG for every /z/x/y.png, requests counted).

Chromium and chromedriver are the Debian packages `chromium` and `chromium-driver`; the test
installs them with apt-get when missing and skips with the reason when that fails. The
screenshot is written to $GYROGATE_ARTIFACTS (default: the test's temporary directory).
"""

from __future__ import annotations

import base64
import contextlib
import datetime
import http.server
import json
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import httpx
import pytest

from gyrogate.event_rules import event_message
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.events import EventStore, parse_events
from gyrogate.fleet.operators import add_operator
from gyrogate.fleet.schema import validate_batch
from gyrogate.fleet.settings import FleetSettings

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_records import batch, wire
from _fleet_server import running_server

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
NOW = float(int(time.time()))


def tile_png(size: int = 256) -> bytes:
    """A light tile with a dark border: the map shows a grid where tiles were drawn."""
    edge, fill = b"\x60\x60\x60", b"\xe8\xe4\xda"
    border = b"\x00" + edge * size
    inner = b"\x00" + edge + fill * (size - 2) + edge
    raw = border + inner * (size - 2) + border

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    head = struct.pack(">IIBBBBB", size, size, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", head)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


class TileServer:
    """A tile server on loopback: the same PNG for any /z/x/y.png, each request counted."""

    def __init__(self):
        png = tile_png()
        self.paths: list[str] = []
        owner = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                if not re.fullmatch(r"/\d+/\d+/\d+\.png", self.path):
                    self.send_error(404)
                    return
                owner.paths.append(self.path)
                self.send_response(200)
                self.send_header("Content-Type", "image/png")
                self.send_header("Content-Length", str(len(png)))
                self.end_headers()
                # the map may have moved on before the tile arrived
                with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                    self.wfile.write(png)

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/{{z}}/{{x}}/{{y}}.png"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


def ensure_chromium() -> str | None:
    """None when chromium and chromedriver are there (installed if need be), else why not."""
    if Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists():
        return None
    if shutil.which("apt-get") is None:
        return "chromium/chromedriver missing and no apt-get to install them"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    try:
        for cmd in (
            ["apt-get", "update", "-qq"],
            ["apt-get", "install", "-y", "-qq", "chromium", "chromium-driver"],
        ):
            done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
            if done.returncode != 0:
                return f"{' '.join(cmd)} failed: {done.stderr.strip()[-300:]}"
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"installing chromium failed: {exc}"
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        return "apt-get ran but chromium/chromedriver are still missing"
    return None


@pytest.fixture(scope="module")
def webdriver(tmp_path_factory):
    why = ensure_chromium()
    if why:
        pytest.skip(why)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [CHROMEDRIVER, f"--port={port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    base = f"http://127.0.0.1:{port}"
    http = httpx.Client(base_url=base, timeout=60)
    deadline = time.monotonic() + 20
    while True:
        try:
            if http.get("/status").json()["value"]["ready"]:
                break
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            proc.kill()
            pytest.skip("chromedriver did not become ready")
        time.sleep(0.1)
    profile = tmp_path_factory.mktemp("chromium-profile")
    args = [
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--window-size=1280,720",
        f"--user-data-dir={profile}",
    ]
    caps = {"capabilities": {"alwaysMatch": {
        "browserName": "chrome",
        "goog:chromeOptions": {"binary": CHROMIUM, "args": args},
    }}}  # fmt: skip
    r = http.post("/session", json=caps)
    if r.status_code != 200:
        proc.kill()
        pytest.skip(f"chromedriver could not start chromium: {r.text[:300]}")
    session = r.json()["value"]["sessionId"]
    try:
        yield http, f"/session/{session}"
    finally:
        http.delete(f"/session/{session}")
        proc.terminate()
        proc.wait(10)


def run_js(webdriver, script):
    http, sess = webdriver
    r = http.post(f"{sess}/execute/sync", json={"script": script, "args": []})
    r.raise_for_status()
    return r.json()["value"]


def wait_js(webdriver, script, pred, timeout_s=15.0):
    deadline = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < deadline:
        value = run_js(webdriver, script)
        if pred(value):
            return value
        time.sleep(0.1)
    raise AssertionError(f"page never satisfied the check; last value {value!r}")


ROWS = """return [...document.querySelectorAll('tr[data-vehicle]')].map(
  r => [r.dataset.vehicle, Number(r.dataset.seq), ...[...r.cells].map(c => c.textContent)]);"""
ARROWS = """return [...document.querySelectorAll('.leaflet-marker-pane .vehicle[data-vehicle]')]
  .map(m => [m.dataset.vehicle, m.querySelector('path.heading').style.transform]);"""
COURSES = """return [...document.querySelectorAll('.leaflet-marker-pane .vehicle[data-vehicle]')]
  .map(m => [m.dataset.vehicle, m.querySelector('line.course').style.transform]);"""
TILES = """return [...document.querySelectorAll('.leaflet-tile-pane img.leaflet-tile-loaded')]
  .filter(i => i.complete && i.naturalWidth === 256).length;"""
TRAILS = """return [...document.querySelectorAll('.leaflet-overlay-pane svg path')]
  .map(p => (p.getAttribute('d') || '').split('L').length - 1);"""
VEHICLE_CHART = """const q = s => document.querySelectorAll(s);
return {heading: [...q('#angles path.heading')].map(p => p.getAttribute('d').split('L').length - 1),
  band: q('#angles polygon.band').length, cog: q('#angles circle.cog').length,
  gps_bad: q('#states rect.gps.state-bad').length, mag_bad: q('#states rect.mag.state-bad').length,
  now: document.querySelector('#now [data-item=heading] b').textContent};"""
EDR_CHART = """const q = s => [...document.querySelectorAll(s)];
return {paths: Object.fromEntries(q('#edr path').map(p => [p.getAttribute('class'),
  p.getAttribute('d').split('L').length])),
  text: document.getElementById('edr-text').textContent};"""
SHOWN_LABELS = """return [...document.querySelectorAll('.leaflet-tooltip.label')]
  .filter(t => getComputedStyle(t).visibility === 'visible').length;"""
CSP_LOG = """window.cspViolations = [];
document.addEventListener('securitypolicyviolation',
  e => window.cspViolations.push(e.violatedDirective + ' ' + e.blockedURI));"""
EVENT_MARKS = """const c = map.getContainer().getBoundingClientRect();
return [...document.querySelectorAll('.leaflet-marker-pane .event[data-vehicle]')].map(m => {
  const r = m.getBoundingClientRect();
  const ll = map.containerPointToLatLng([r.left + r.width / 2 - c.left,
    r.top + r.height / 2 - c.top]);
  return [m.dataset.vehicle, m.dataset.kind, Number(m.dataset.peakG), Number(m.dataset.t),
    m.title, ll.lat, ll.lng, r.width > 0 && r.height > 0];
});"""
CHART_EVENTS = """return [...document.querySelectorAll('#angles g.event')].map(g => [g.dataset.kind,
  Number(g.dataset.peakG), g.querySelector('text').textContent,
  g.querySelector('title').textContent, Number(g.querySelector('line').getAttribute('x1'))]);"""
LABELS = (
    """return [...document.querySelectorAll('.leaflet-tooltip.label')].map(t => t.textContent);"""
)


def element(webdriver, css):
    http, sess = webdriver
    r = http.post(f"{sess}/element", json={"using": "css selector", "value": css})
    r.raise_for_status()
    return f"{sess}/element/" + next(iter(r.json()["value"].values()))


def sign_in(webdriver, base, name, password):
    """Open the live page, get sent to the login page, type the credentials, submit."""
    http, sess = webdriver
    http.post(f"{sess}/url", json={"url": f"{base}/live"}).raise_for_status()
    wait_js(webdriver, "return location.pathname", lambda p: p == "/login")
    http.post(f"{element(webdriver, '#name')}/value", json={"text": name}).raise_for_status()
    pw = element(webdriver, "#password")
    http.post(f"{pw}/value", json={"text": password}).raise_for_status()
    http.post(f"{element(webdriver, '#signin')}/click", json={}).raise_for_status()


def store_event(db, vid, seq, kind, peak_g, t_s, lat=None, lon=None):
    """A driving event as the ingest stores it (fleet.events, from the car's message)."""
    event = {"kind": kind, "start_s": t_s, "end_s": t_s + 0.5, "peak_g": peak_g}
    event.update(lat_deg=lat, lon_deg=lon, saturated=False, gps_checked=True)
    rows, rejects = parse_events(json.dumps([event_message(vid, seq, event)]).encode(), vid)
    assert rejects == []
    EventStore(db.engine).store(rows)


def store(db, vid, seq, t_s=NOW - 3, **fields):
    result = validate_batch(batch([wire(vid, seq=seq, t_s=t_s, **fields)]), vid)
    assert result.rejects == []
    db.insert_rows(result.rows)


@pytest.mark.slow
def _edr_window(db, tmp_path, vehicle: str) -> int:
    """A crash window of `vehicle` made by the car's recorder, stored whole on the fleet as
    its worker stores it (tests/test_edr_upload.py); the steps of its delta-v series."""
    from gyrogate.edr_wire import parse_message
    from gyrogate.fleet.edr import EdrFleetStore
    from gyrogate.storage.edr_upload import EdrUploadQueue
    from tests.test_edr_upload import _window

    store, edr_id = _window(tmp_path)
    upload = EdrUploadQueue.open(store)
    messages = []
    while (nxt := upload.next_message(vehicle)) is not None:
        messages.append(parse_message(nxt[2], vehicle))
        upload.accepted(edr_id, nxt[1])
    assert EdrFleetStore(db.engine).store(messages) == [(vehicle, edr_id)]
    steps = len(messages[0]["summary"]["delta_v"]["t_s"])
    upload.close()
    store.close()
    return steps


def test_live_page_shows_vehicles_and_updates(webdriver, tmp_path):
    db = FleetDB.open(str(tmp_path / "fleet.db"))
    store(db, "car-001", 1, lat=48.1400, lon=11.5700, heading_deg=45.0, speed_mps=13.9)
    for i in range(6):  # car-002's track of the last minutes: a zigzag from the west
        lat, lon = 48.1350 + 0.0008 * (i % 2), 11.5740 + 0.001 * i
        store(db, "car-002", 1 + i, t_s=NOW - 300 + 45 * i, lat=lat, lon=lon)
    store(db, "car-002", 7, lat=48.1350, lon=11.5800, heading_deg=180.0, mag_ok=False)
    # car-003's clock is two hours behind: "last seen" counts from the server's receipt.
    kw = dict(lat=48.1380, lon=11.5620, heading_deg=300.0, gps_ok=False)
    store(db, "car-003", 3, t_s=NOW - 7200, **kw)
    db.upsert_statuses([("car-001", True, NOW - 60), ("car-003", True, NOW - 60)])
    # Driving events: two of car-002's on its track; car-001's has no position (not on the map).
    store_event(db, "car-002", 1, "braking", 0.62, NOW - 255, lat=48.1358, lon=11.5750)
    store_event(db, "car-002", 2, "cornering", 0.45, NOW - 120, lat=48.1350, lon=11.5780)
    store_event(db, "car-001", 1, "impact", 4.2, NOW - 30)
    edr_steps = _edr_window(db, tmp_path, "car-002")
    http, sess = webdriver
    add_operator(db, "alice", "correct horse battery staple")
    with (
        TileServer() as tiles,
        running_server(
            db,
            FleetSettings(
                live_poll_s=0.2, tile_url=tiles.url, tile_attribution="test tiles <b>&</b>"
            ),
        ) as base,
    ):
        # Every Content-Security-Policy violation of a page is recorded for the checks below.
        http.post(
            f"{sess}/goog/cdp/execute",
            json={"cmd": "Page.addScriptToEvaluateOnNewDocument", "params": {"source": CSP_LOG}},
        ).raise_for_status()
        sign_in(webdriver, base, "alice", "wrong password")
        message = "return document.getElementById('message').textContent"
        assert wait_js(webdriver, message, bool) == "wrong operator name or password"
        sign_in(webdriver, base, "alice", "correct horse battery staple")
        wait_js(webdriver, "return location.pathname", lambda p: p == "/live")
        who = "return document.getElementById('operator').textContent"
        assert run_js(webdriver, who) == "alice"
        # the session cookie is not readable by the page's scripts
        assert "gyrogate_session" not in run_js(webdriver, "return document.cookie")
        rows = wait_js(webdriver, ROWS, lambda v: len(v) == 3)
        by_id = {r[0]: r for r in rows}
        assert by_id["car-001"][1] == 1 and by_id["car-001"][3] == "45.0°"
        assert by_id["car-001"][5] == "50.0"  # 13.9 m/s in km/h
        assert by_id["car-002"][7] == "rejected" and by_id["car-002"][6] == "ok"
        assert by_id["car-003"][6] == "no fix"
        assert by_id["car-003"][9].endswith(" s")  # received seconds ago, its record 2 h old
        assert [by_id[v][8] for v in ("car-001", "car-002", "car-003")] == ["online", "-", "online"]
        arrows = dict(wait_js(webdriver, ARROWS, lambda v: len(v) == 3))
        assert arrows["car-002"] == "rotate(180deg)" and arrows["car-003"] == "rotate(300deg)"
        assert dict(run_js(webdriver, COURSES))["car-001"] == "rotate(87deg)"
        # Tiles come from the configured server (the page's CSP allows it) and are drawn.
        assert wait_js(webdriver, TILES, lambda n: n >= 4) >= 4
        assert len(tiles.paths) >= 4
        # car-002's trail: a polyline of its stored track in the overlay pane's SVG.
        assert max(wait_js(webdriver, TRAILS, lambda v: v and max(v) >= 5)) >= 5
        assert sorted(wait_js(webdriver, LABELS, lambda v: len(v) == 3))[0] == "car-001 50 km/h"
        # The driving events with a position are marked where they happened, with kind,
        # peak g and time; a page that drew no markers fails here.
        marks = wait_js(webdriver, EVENT_MARKS, lambda v: len(v) == 2)
        by_kind = {m[1]: m for m in marks}
        braking = by_kind["braking"]
        assert braking[:4] == ["car-002", "braking", 0.62, NOW - 255]
        when = datetime.datetime.fromtimestamp(NOW - 255, datetime.UTC).isoformat()[:19]
        assert braking[4] == f"car-002: braking, peak 0.62 g, {when}.000Z"
        assert braking[5] == pytest.approx(48.1358, abs=2e-4) and braking[7]
        assert braking[6] == pytest.approx(11.5750, abs=2e-4)
        assert by_kind["cornering"][4].startswith("car-002: cornering, peak 0.45 g, ")
        credit = "return document.querySelector('.leaflet-control-attribution').textContent"
        assert "test tiles <b>&</b>" in run_js(webdriver, credit)
        # Zoomed out, the labels would overprint each other: one is left; fitted, all three.
        run_js(webdriver, "map.setZoom(4, {animate: false})")
        assert wait_js(webdriver, SHOWN_LABELS, lambda n: n == 1) == 1
        run_js(webdriver, "document.getElementById('fit').click()")
        assert wait_js(webdriver, SHOWN_LABELS, lambda n: n == 3) == 3
        assert run_js(webdriver, "return window.cspViolations") == []

        # A new record and a new vehicle reach the open page without a reload.
        store(db, "car-002", 8, lat=48.1352, lon=11.5801, heading_deg=270.0, mag_ok=True)
        store(db, "car-004", 1, lat=48.1420, lon=11.5760, heading_deg=90.0, speed_mps=25.0)
        db.upsert_statuses([("car-003", False, NOW - 1)])  # its last will
        rows = wait_js(
            webdriver,
            ROWS,
            lambda v: (
                len(v) == 4
                and dict((r[0], r[1]) for r in v).get("car-002") == 8
                and dict((r[0], r[8]) for r in v).get("car-003") == "offline"
            ),
        )
        by_id = {r[0]: r for r in rows}
        assert by_id["car-002"][3] == "270.0°" and by_id["car-002"][7] == "ok"
        arrows = wait_js(webdriver, ARROWS, lambda v: len(v) == 4)
        assert dict(arrows)["car-002"] == "rotate(270deg)"
        assert run_js(webdriver, "return window.cspViolations") == []
        shot = http.get(f"{sess}/screenshot").json()["value"]

        # The vehicle's name opens its page: heading with its sigma band, GPS course, speed
        # and states, drawn from the query API.
        # (the board is redrawn every second: a WebDriver element would go stale)
        run_js(webdriver, "document.querySelector('tr[data-vehicle=\"car-002\"] a').click()")
        wait_js(webdriver, "return location.pathname", lambda p: p == "/vehicle/car-002")
        wait_js(webdriver, "return document.body.dataset.samples", lambda n: n == "8")
        chart = run_js(webdriver, VEHICLE_CHART)
        assert chart["heading"] == [7] and chart["band"] == 1 and chart["cog"] == 8
        assert chart["gps_bad"] == 0 and chart["mag_bad"] == 1
        assert chart["now"] == "270.0° ± 0.8"
        # Its events are marked on the heading chart, in time order, and listed.
        marks = sorted(wait_js(webdriver, CHART_EVENTS, lambda v: len(v) == 2), key=lambda m: m[4])
        assert [m[:3] for m in marks] == [
            ["braking", 0.62, "braking 0.62 g"],
            ["cornering", 0.45, "cornering 0.45 g"],
        ]
        assert marks[0][3].startswith(f"braking {when}.000Z, peak 0.62 g")
        assert marks[0][4] < marks[1][4] - 50  # placed by time: 135 s apart in a 10 min window
        assert run_js(webdriver, "return document.querySelectorAll('#events li').length") == 2
        # its event data recorder window, whole on the fleet: the summary and the delta-v
        wait_js(webdriver, "return document.getElementById('edr').dataset.edr", lambda v: v == "1")
        edr = run_js(webdriver, EDR_CHART)
        assert edr["paths"] == {"dv-lon": edr_steps, "dv-lat": edr_steps, "dv-res": edr_steps}
        assert edr["text"].startswith("EDR window 1 at ") and "max delta-v 0.0" in edr["text"]
        assert run_js(webdriver, "return window.cspViolations") == []
        vehicle_shot = http.get(f"{sess}/screenshot").json()["value"]
        http.post(f"{sess}/url", json={"url": f"{base}/live"}).raise_for_status()
        wait_js(webdriver, ROWS, lambda v: len(v) == 4)

        # Signing out ends the session: the page sends the browser back to the login page.
        http.post(f"{element(webdriver, '#logout')}/click", json={}).raise_for_status()
        wait_js(webdriver, "return location.pathname", lambda p: p == "/login")
        http.post(f"{sess}/url", json={"url": f"{base}/live"}).raise_for_status()
        wait_js(webdriver, "return location.pathname", lambda p: p == "/login")
    png = base64.b64decode(shot)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    out = Path(os.environ.get("GYROGATE_ARTIFACTS", tmp_path))
    out.mkdir(parents=True, exist_ok=True)
    (out / "fleet_live.png").write_bytes(png)
    (out / "fleet_vehicle.png").write_bytes(base64.b64decode(vehicle_shot))
    db.close()
