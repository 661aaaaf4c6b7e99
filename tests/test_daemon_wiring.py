"""The daemon wired end to end, as real processes: `gyrogate run --sim` with the uplink over the
LEON-G100 emulator into a real mosquitto (with a password read from a secret file), the HTTP
publisher into the real fleet server (a token from `fleet add-vehicle`), the gpsd output to a
real TCP client, the WMM declination, the magnetometer calibration, and refused secrets."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from gyrogate.bench.mqtt_broker import free_port, run_broker
from gyrogate.storage import BlockStore
from gyrogate.storage.recording import database_path
from gyrogate.uplink.wire import decode_batch

# The least a run must show to prove records flowed. Never a count derived from the run's
# duration: under --speed the emulators follow the wall clock, so a loaded machine gets fewer.
MIN_RECORDS = 5

# [daemon] last: a test's own settings appended to FAST land in that table.
FAST = """
# These tests follow the record flow at its full rate: every 1 Hz candidate is saved.
[records]
policy = "every_second"

[daemon]
status_interval_s = 0.2
state_save_interval_s = 2.0
"""

# Short modem timeouts and supervision (the emulator answers in milliseconds).
MODEM = """
[uplink.modem]
port = "{port}"
command_timeout_s = 2.0
connect_timeout_s = 10.0
dns_timeout_s = 5.0
registration_timeout_s = 5.0
poll_s = 1.0
backoff_initial_s = 0.2
backoff_max_s = 2.0
reset_boot_s = 1.0
"""

PUMP = """
[uplink.pump]
ack_timeout_s = 8.0
idle_s = 0.2
retry_initial_s = 0.2
retry_max_s = 2.0
"""

FLEET_SERVE = [sys.executable, "-m", "gyrogate", "fleet", "serve"]
FAST_LINK = {"rtt_min_s": 0.05, "rtt_max_s": 0.1, "up_bps": 200_000.0, "down_bps": 400_000.0}


def run_daemon(
    tmp: Path, config: str, *args: str, timeout_s: float = 90.0
) -> tuple[subprocess.CompletedProcess, Path]:
    data = tmp / "data"
    cfg = tmp / "sim.toml"
    cfg.write_text(FAST + config, encoding="utf-8")
    cmd = [sys.executable, "-m", "gyrogate", "run", "--sim", "paper10", "--quiet"]
    cmd += ["--data-dir", str(data), "--sim-config", str(cfg), *args]
    log = tmp / "daemon.log"
    with open(log, "w", encoding="utf-8") as out, open(tmp / "daemon.err", "w") as err:
        rc = subprocess.run(cmd, stdout=out, stderr=err, timeout=timeout_s).returncode
    proc = subprocess.CompletedProcess(
        cmd, rc, log.read_text(encoding="utf-8"), (tmp / "daemon.err").read_text("utf-8")
    )
    return proc, data


def status_of(data: Path) -> dict:
    return json.loads((data / "status.json").read_text(encoding="utf-8"))


def secret_file(tmp: Path, name: str, value: str, mode: int = 0o600) -> Path:
    path = tmp / name
    path.write_text(value + "\n", encoding="utf-8")
    path.chmod(mode)
    return path


def stored_records(data: Path) -> list:
    with BlockStore.open(database_path(data), read_only=True) as store:
        return store.heading_records()


class _Subscriber:
    """A paho subscriber that logs in; keeps every heading payload."""

    def __init__(self, host: str, port: int, user: str, password: str) -> None:
        import paho.mqtt.client as mqtt

        self.payloads: list[bytes] = []
        self.topics: set[str] = set()
        self._lock = threading.Lock()
        ready = threading.Event()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="wiring-sub")
        if user:
            self.client.username_pw_set(user, password)

        def on_connect(c, _u, _f, rc, _p):
            if not rc.is_failure:
                c.subscribe("gyrogate/v1/+/heading", qos=1)
                ready.set()

        def on_message(_c, _u, msg):
            with self._lock:
                self.payloads.append(bytes(msg.payload))
                self.topics.add(msg.topic)

        self.client.on_connect = on_connect
        self.client.on_message = on_message
        self.client.connect(host, port)
        self.client.loop_start()
        if not ready.wait(10):
            raise RuntimeError("subscriber could not log in")
        time.sleep(0.2)

    def seqs(self) -> list[int]:
        with self._lock:
            out = []
            for p in self.payloads:
                batch = decode_batch(p)  # CBOR (uplink.encoding's default) or JSON
                assert isinstance(batch, list)
                out += [r["seq"] for r in batch]
            return out

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


@pytest.mark.slow
@pytest.mark.skipif(not shutil.which("mosquitto_passwd"), reason="needs mosquitto")
def test_mqtt_over_the_modem_emulator_with_a_password_file(tmp_path: Path) -> None:
    from gyrogate.sim.leon_g100 import LeonEmulator

    password = "pw-" + os.urandom(8).hex()
    pw_file = secret_file(tmp_path, "mqtt-password", password)
    with (
        run_broker(users={"car-001": password, "reader": "reader-pw"}) as broker,
        LeonEmulator(**FAST_LINK) as emu,
    ):
        sub = _Subscriber(broker.host, broker.port, "reader", "reader-pw")
        try:
            config = (
                '[uplink]\nenabled = true\ntransport = "modem"\nprotocol = "mqtt"\n'
                + MODEM.format(port=emu.port)
                + f'[uplink.mqtt]\nhost = "localhost"\nport = {broker.port}\n'
                f'username = "car-001"\npassword = "file:{pw_file}"\nkeepalive_s = 30\n' + PUMP
            )
            args = ("--speed", "10", "--duration", "60", "--drain-s", "30")
            proc, data = run_daemon(tmp_path, config, *args)
            assert proc.returncode == 0, proc.stderr[-3000:]
            st = status_of(data)
            records = stored_records(data)
            deadline = time.monotonic() + 5
            while len(set(sub.seqs())) < len(records) and time.monotonic() < deadline:
                time.sleep(0.1)
            seqs = sorted(set(sub.seqs()))
        finally:
            sub.close()
    # Every record stored, numbered from 1 without a hole, reached the broker. How many there
    # are depends on how soon the first fix came on a loaded machine (the emulators are paced
    # by the wall clock times --speed), so the count only has to show that records flowed.
    assert len(records) >= MIN_RECORDS
    assert seqs == list(range(1, len(records) + 1)) == [r.seq for r in records]
    assert sub.topics == {"gyrogate/v1/car-001/heading"}
    # The outbox drained before the exit; status carries the uplink's own view.
    assert st["outbox"]["backlog"] == 0
    up = st["uplink"]
    assert up["enabled"] and up["transport"] == "modem" and up["protocol"] == "mqtt"
    assert up["modem"]["state"] == "online"
    assert up["pump"]["records_acked"] == len(records)
    text_status = subprocess.run(
        [sys.executable, "-m", "gyrogate", "status", "--data-dir", str(data)],
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout
    assert "uplink modem/mqtt" in text_status
    # The password (logged in with) is nowhere in the log nor the status.
    assert password not in proc.stdout + proc.stderr
    assert password not in (data / "status.json").read_text(encoding="utf-8")


@pytest.mark.slow
def test_http_direct_into_the_fleet_server_with_a_token_file(tmp_path: Path) -> None:
    from gyrogate.fleet.db import FleetDB

    fleet_db = tmp_path / "fleet.db"
    port = free_port()
    add = subprocess.run(
        [
            sys.executable,
            "-m",
            "gyrogate",
            "fleet",
            "add-vehicle",
            "car-001",
            "--db",
            str(fleet_db),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert add.returncode == 0, add.stderr
    token = add.stdout.strip()
    token_file = secret_file(tmp_path, "http-token", token)
    server = subprocess.Popen(
        [*FLEET_SERVE, "--db", str(fleet_db), "--http", f"127.0.0.1:{port}", "--mqtt", ""],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        config = (
            # JSON: the headings landed are compared with the stored ones exactly below.
            '[uplink]\nenabled = true\ntransport = "direct"\nprotocol = "http"\n'
            'encoding = "json"\n'
            f'[uplink.http]\nurl = "http://127.0.0.1:{port}/api/v1/records"\n'
            f'token = "file:{token_file}"\ntimeout_s = 5.0\n' + PUMP
        )
        args = ("--speed", "10", "--duration", "30", "--drain-s", "20")
        proc, data = run_daemon(tmp_path, config, *args)
    finally:
        server.terminate()
        server.wait(15)
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = stored_records(data)
    assert len(records) >= MIN_RECORDS
    st = status_of(data)
    assert st["outbox"]["backlog"] == 0
    assert st["uplink"]["publisher"]["last"] == 200
    db = FleetDB.open(str(fleet_db))
    try:
        with db.engine.connect() as conn:
            from sqlalchemy import text

            rows = conn.execute(
                text("SELECT seq, heading_deg FROM headings WHERE vehicle = 'car-001'")
            ).all()
    finally:
        db.close()
    landed = dict(rows)
    assert sorted(landed) == [r.seq for r in records]
    assert np.allclose([landed[r.seq] for r in records], [r.heading_deg for r in records])
    secret_part = token.rsplit(".", 1)[1]
    assert secret_part not in proc.stdout + proc.stderr
    assert secret_part not in (data / "status.json").read_text(encoding="utf-8")


def test_a_group_readable_secret_file_is_refused_with_the_reason(tmp_path: Path) -> None:
    loose = secret_file(tmp_path, "token", "abcd.efgh", mode=0o644)
    config = (
        '[uplink]\nenabled = true\ntransport = "direct"\nprotocol = "http"\n'
        f'[uplink.http]\nurl = "http://127.0.0.1:9/x"\ntoken = "file:{loose}"\n'
    )
    proc, _ = run_daemon(tmp_path, config, "--duration", "5", timeout_s=60)
    assert proc.returncode == 2
    assert "uplink.http.token" in proc.stderr
    assert "mode 0644" in proc.stderr and f"chmod 600 {loose}" in proc.stderr


def test_a_bare_secret_value_is_a_configuration_error_naming_the_key(tmp_path: Path) -> None:
    config = '[uplink.mqtt]\npassword = "hunter2"\n'
    proc, _ = run_daemon(tmp_path, config, "--duration", "5", timeout_s=60)
    assert proc.returncode == 2
    assert "uplink.mqtt.password holds a value, not a secret spec" in proc.stderr
    assert "hunter2" not in proc.stderr
    check = subprocess.run(
        [sys.executable, "-m", "gyrogate", "config", "check", str(tmp_path / "sim.toml")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert check.returncode == 2
    assert "uplink.mqtt.password holds a value" in check.stdout


def _watch(port: int, lines: list[dict], stop: threading.Event) -> None:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not stop.is_set():
        try:
            sock = socket.create_connection(("127.0.0.1", port), timeout=1.0)
            break
        except OSError:
            time.sleep(0.05)
    else:
        return
    with sock:
        sock.sendall(b'?WATCH={"enable":true,"json":true};\n')
        sock.settimeout(0.5)
        buf = b""
        while not stop.is_set():
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                lines.append(json.loads(line))


def test_gpsd_client_gets_tpv_and_att_and_the_wmm_declination_shows(tmp_path: Path) -> None:
    from gyrogate.estimator.declination import earth_field
    from gyrogate.sim.world import World

    port = free_port()
    lines: list[dict] = []
    stop = threading.Event()
    watcher = threading.Thread(target=_watch, args=(port, lines, stop), daemon=True)
    watcher.start()
    config = f"[gpsd]\nenabled = true\nport = {port}\n"
    args = ("--speed", "10", "--duration", "30", "--declination", "wmm")
    proc, data = run_daemon(tmp_path, config, *args)
    stop.set()
    watcher.join(5)
    assert proc.returncode == 0, proc.stderr[-3000:]
    st = status_of(data)
    records = stored_records(data)
    classes = [x["class"] for x in lines]
    assert classes[0] == "VERSION" and "WATCH" in classes
    tpv = [x for x in lines if x["class"] == "TPV" and x.get("mode", 0) >= 2]
    att = [x for x in lines if x["class"] == "ATT"]
    assert len(tpv) >= MIN_RECORDS and len(att) >= MIN_RECORDS
    # Every ATT is a stored heading record (same time, heading to the 0.01 deg it is sent with).
    by_time = {round(r.t_unix_s, 2): r for r in records}
    from datetime import datetime

    for a in att:
        t = datetime.fromisoformat(a["time"].replace("Z", "+00:00")).timestamp()
        rec = min(records, key=lambda r: abs(r.t_unix_s - t))
        assert abs(rec.t_unix_s - t) < 0.01
        assert abs((a["heading"] - rec.heading_deg + 180) % 360 - 180) <= 0.006
    assert by_time
    # The newest ATT is the heading status showed at the end, within the last record interval.
    last = records[-1]
    assert abs((att[-1]["heading"] - last.heading_deg + 180) % 360 - 180) <= 0.006
    assert st["estimate"]["t_unix_s"] - last.t_unix_s < 1.5
    # Declination: the WMM's at the first valid fix (the scenario's place and date).
    with BlockStore.open(database_path(data), read_only=True) as store:
        first = next(f for f in store.fixes() if f.valid)
    expected = earth_field(first.lat_deg, first.lon_deg, first.alt_m, first.t_unix_s)
    e = st["estimate"]
    assert e["source"] == "wmm"
    assert e["declination_deg"] == pytest.approx(expected.declination_deg, abs=1e-9)
    world = World.from_scenario("paper10")
    # Sofia in late 2023: about 5.7 deg east (NOAA's calculator), not the scenario's value.
    assert 5.0 < e["declination_deg"] < 6.5
    assert abs(e["declination_deg"] - world.declination_deg) > 0.5


def test_without_the_wmm_flag_the_scenario_declination_stays(tmp_path: Path) -> None:
    from gyrogate.sim.world import World

    proc, data = run_daemon(tmp_path, "", "--speed", "10", "--duration", "5")
    assert proc.returncode == 0, proc.stderr[-3000:]
    e = status_of(data)["estimate"]
    assert e["source"] == "scenario"
    assert e["declination_deg"] == pytest.approx(World.from_scenario("paper10").declination_deg)


class _Capture:
    """An estimator that keeps the magnetometer it is fed (and returns level zeros)."""

    name = "capture"

    def __init__(self) -> None:
        self.mag: list[np.ndarray] = []

    def update(self, imu, gps):
        from gyrogate.records import HeadingSeries

        self.mag.append(imu.mag_gauss.copy())
        n = len(imu)
        z = np.zeros(n)
        return HeadingSeries(imu.t_s.copy(), z, z, z, np.zeros((n, 3)), z + 1.0)

    def get_state(self):
        return {}

    def set_state(self, state) -> None:
        pass


HARD = [0.031, -0.052, 0.017]
SOFT = [[1.08, 0.02, 0.0], [0.02, 0.93, 0.01], [0.0, 0.01, 1.0]]


def test_pipeline_gives_the_estimator_the_calibrated_magnetometer() -> None:
    from gyrogate.daemon.pipeline import Pipeline
    from gyrogate.drivers.adis16405 import registers as r
    from gyrogate.drivers.adis16405.codec import encode_signed
    from gyrogate.drivers.adis16405.mounting import Mounting

    mounting = Mounting.parse(["+x", "+y", "+z"])
    rng = np.random.default_rng(3)
    mag = rng.uniform(-0.4, 0.4, (80, 3))

    def frame(m: np.ndarray) -> list[int]:
        az = encode_signed(round(-1.0 / r.ACCEL_G_PER_LSB), 14)
        mw = [encode_signed(round(v / r.MAG_GAUSS_PER_LSB), 14) for v in m]
        body = [round(5.0 / r.SUPPLY_V_PER_LSB), 0, 0, 0, 0, 0, az, *mw, 0, 0]
        return [r.FLAG_ND | w for w in body]

    words = np.array([frame(m) for m in mag], dtype=np.uint16)
    t = 1.7e9 + np.arange(80) / 240.0
    raw, cal = _Capture(), _Capture()
    for est, mag_cal in ((raw, None), (cal, (HARD, SOFT))):
        p = Pipeline(
            est, gyro_range_dps=300, mounting=mounting, vehicle="v", method="x", mag_cal=mag_cal
        )
        p.add_block(words[:40], t[:40])
        p.add_block(words[40:], t[40:])
        p.advance(final=True)
    measured = np.vstack(raw.mag)
    expected = (measured - np.array(HARD)) @ np.array(SOFT).T
    assert np.allclose(np.vstack(cal.mag), expected, atol=1e-12)
    assert not np.allclose(measured, expected, atol=0.01)


@pytest.mark.slow
def test_mag_cal_file_is_applied_live_as_replay_applies_it(tmp_path: Path) -> None:
    from gyrogate.daemon.pipeline import replay_recording
    from gyrogate.estimator.api import EstimatorContext, make_estimator
    from gyrogate.sim.world import World

    cal_file = tmp_path / "magcal.json"
    cal_file.write_text(json.dumps({"hard_iron_gauss": HARD, "soft_iron": SOFT}), "utf-8")
    config = f'gps_hold_s = 10.0\n[estimator]\nmag_cal_file = "{cal_file}"\n'
    proc, data = run_daemon(tmp_path, config, "--speed", "4", "--duration", "16")
    assert proc.returncode == 0, proc.stderr[-3000:]
    world = World.from_scenario("paper10")
    ctx = EstimatorContext(world.declination_deg, world.field_norm_gauss, world.dip_deg)
    with BlockStore.open(database_path(data), read_only=True) as store:
        live = store.heading_records()
        calibrated = replay_recording(store, make_estimator("fused", ctx), (HARD, SOFT))
        uncalibrated = replay_recording(store, make_estimator("fused", ctx))
    t = np.array([r.t_unix_s for r in live])
    heading = np.array([r.heading_deg for r in live])
    assert len(live) >= MIN_RECORDS
    idx = np.searchsorted(calibrated.t_s, t)
    assert np.allclose(calibrated.heading_deg[idx], heading, atol=1e-9, rtol=0)
    # Without the calibration the same recording gives other headings: it was applied.
    assert not np.allclose(uncalibrated.heading_deg[idx], heading, atol=1e-3, rtol=0)


@pytest.mark.slow
def test_sigterm_with_the_uplink_exits_in_time_and_loses_nothing(tmp_path: Path) -> None:
    """The emulator's GPRS link (27 kbit/s, RTT 0.5-1 s) with records in flight: SIGTERM
    exits 0 within 5 s, and every stored record either reached the broker or is still in
    the outbox for the next start."""
    import signal

    from gyrogate.sim.leon_g100 import LeonEmulator

    with run_broker() as broker, LeonEmulator() as emu:
        sub = _Subscriber(broker.host, broker.port, "", "")
        data = tmp_path / "data"
        cfg = tmp_path / "sim.toml"
        cfg.write_text(
            FAST
            + "[uplink]\nenabled = true\n"
            + MODEM.format(port=emu.port)
            + f'[uplink.mqtt]\nhost = "localhost"\nport = {broker.port}\n'
            + PUMP,
            encoding="utf-8",
        )
        cmd = [sys.executable, "-m", "gyrogate", "run", "--sim", "paper10", "--quiet"]
        cmd += ["--data-dir", str(data), "--sim-config", str(cfg), "--speed", "20"]
        with open(tmp_path / "daemon.log", "w") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
            try:
                deadline = time.monotonic() + 40
                while len(set(sub.seqs())) < 20 and time.monotonic() < deadline:
                    time.sleep(0.1)
                assert len(set(sub.seqs())) >= 20, (tmp_path / "daemon.log").read_text()
                t0 = time.monotonic()
                proc.send_signal(signal.SIGTERM)
                rc = proc.wait(10)
                exit_s = time.monotonic() - t0
            finally:
                if proc.poll() is None:
                    proc.kill()
        time.sleep(1.0)  # acknowledged publishes still on their way to the subscriber
        received = set(sub.seqs())
        sub.close()
    assert rc == 0 and exit_s < 5.0, exit_s
    with BlockStore.open(database_path(data), read_only=True) as store:
        stored = [r.seq for r in store.heading_records()]
        waiting = {e.record.seq for e in store.outbox_peek(100_000, include_parked=True)}
    assert stored == list(range(1, len(stored) + 1))
    assert set(stored) <= received | waiting
    assert not (received - set(stored))


def test_a_restart_takes_the_wmm_declination_from_the_newest_stored_fix(tmp_path: Path) -> None:
    from gyrogate.estimator.declination import earth_field

    args = ("--speed", "10", "--duration", "5", "--declination", "wmm")
    first, data = run_daemon(tmp_path, "", *args)
    assert first.returncode == 0, first.stderr[-3000:]
    assert status_of(data)["estimate"]["at"] == "first fix"
    with BlockStore.open(database_path(data), read_only=True) as store:
        newest = [f for f in store.fixes() if f.valid][-1]
    again, _ = run_daemon(tmp_path, "", *args)
    assert again.returncode == 0, again.stderr[-3000:]
    e = status_of(data)["estimate"]
    expected = earth_field(newest.lat_deg, newest.lon_deg, newest.alt_m, newest.t_unix_s)
    assert e["source"] == "wmm" and e["at"] == "stored fix"
    assert e["declination_deg"] == pytest.approx(expected.declination_deg, abs=1e-9)
