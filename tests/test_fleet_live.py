"""The live page in a real headless Chromium, driven through chromedriver (W3C WebDriver),
reached through the login page as an operator does.

Chromium and chromedriver are the Debian packages `chromium` and `chromium-driver`; the test
installs them with apt-get when missing and skips with the reason when that fails. The
screenshot is written to $GYROGATE_ARTIFACTS (default: the test's temporary directory).
"""

from __future__ import annotations

import base64
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.operators import add_operator
from gyrogate.fleet.schema import validate_batch
from gyrogate.fleet.settings import FleetSettings

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_records import batch, wire
from _fleet_server import running_server

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
NOW = float(int(time.time()))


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
ARROWS = """return [...document.querySelectorAll('g[data-vehicle]')].map(g => [g.dataset.vehicle,
  (g.querySelector('path') || {getAttribute: () => null}).getAttribute('transform')]);"""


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


def store(db, vid, seq, **fields):
    result = validate_batch(batch([wire(vid, seq=seq, t_s=NOW - 3, **fields)]), vid)
    assert result.rejects == []
    db.insert_rows(result.rows)


@pytest.mark.slow
def test_live_page_shows_vehicles_and_updates(webdriver, tmp_path):
    db = FleetDB.open(str(tmp_path / "fleet.db"))
    store(db, "car-001", 1, lat=48.1400, lon=11.5700, heading_deg=45.0, speed_mps=13.9)
    store(db, "car-002", 7, lat=48.1350, lon=11.5800, heading_deg=180.0, mag_ok=False)
    store(db, "car-003", 3, lat=48.1380, lon=11.5620, heading_deg=300.0, gps_ok=False)
    db.upsert_statuses([("car-001", True, NOW - 60), ("car-003", True, NOW - 60)])
    http, sess = webdriver
    settings = FleetSettings(live_poll_s=0.2)
    add_operator(db, "alice", "correct horse battery staple")
    with running_server(db, settings) as base:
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
        assert [by_id[v][8] for v in ("car-001", "car-002", "car-003")] == ["online", "-", "online"]
        arrows = dict(run_js(webdriver, ARROWS))
        assert arrows["car-002"] == "rotate(180.0)" and arrows["car-003"] == "rotate(300.0)"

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
        assert dict(run_js(webdriver, ARROWS))["car-002"] == "rotate(270.0)"
        shot = http.get(f"{sess}/screenshot").json()["value"]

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
    db.close()
