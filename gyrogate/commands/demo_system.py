"""The full demo: every part of gyrogate running together on this machine.

    MQTT broker (mosquitto on a free port, or amqtt)      fleet server (SQLite, HTTP + MQTT)
            ^                                                      ^
    LEON-G100 emulator on a pty  <-- AT commands --  `gyrogate run --sim` (the daemon on the
    (bridges its sockets to TCP)                     emulated ADIS16405 and LEA-6S)

Each part is the production code: the daemon and the fleet server are separate processes
started with the same commands an installer uses; only the devices are emulated.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

VEHICLE = "demo-car"
DEMO_OPERATOR = "demo"
SCENARIO = "paper10"


def _gyrogate() -> list[str]:
    return [sys.executable, "-m", "gyrogate"]


def _wait_http(url: str, timeout_s: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the fleet server exited with code {proc.returncode}")
        try:
            with urllib.request.urlopen(url, timeout=1.0):
                return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"the fleet server did not answer {url} within {timeout_s:.0f} s")


def _register_vehicle(db_path: Path, password_file: Path) -> str:
    """The fleet server takes records of registered vehicles only (MQTT: no token needed);
    its query API and live page need an operator: `demo`, with a random password written to
    `password_file` (0600). Returns an API token of that operator."""
    import secrets

    from gyrogate.commands.fleet import write_secret_file
    from gyrogate.fleet.db import FleetDB
    from gyrogate.fleet.operators import add_operator, add_token

    db = FleetDB.open(str(db_path))
    try:
        db.register_vehicles([VEHICLE])
        password = secrets.token_urlsafe(12)
        add_operator(db, DEMO_OPERATOR, password)
        write_secret_file(str(password_file), password)
        return add_token(db, DEMO_OPERATOR)
    finally:
        db.close()


def _fleet_rows(db_path: Path) -> tuple[int, int]:
    """(records stored, distinct seq) for the demo vehicle; (0, 0) before the first."""
    if not db_path.exists():
        return 0, 0
    try:
        with contextlib.closing(sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)) as conn:
            n, distinct = conn.execute(
                "SELECT count(*), count(DISTINCT seq) FROM headings WHERE vehicle = ?",
                (VEHICLE,),
            ).fetchone()
    except sqlite3.Error:
        return 0, 0
    return int(n), int(distinct)


def _status(recording: Path) -> dict:
    try:
        return json.loads((recording / "status.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


_last_plain_line_s = 0.0


def _line(text: str, final: bool = False) -> None:
    """A status line rewritten in place on a terminal; every 10 s a new line otherwise."""
    global _last_plain_line_s
    if sys.stdout.isatty():
        print("\r" + text[:118].ljust(118), end="\n" if final else "", flush=True)
    elif final or time.monotonic() - _last_plain_line_s >= 10.0:
        _last_plain_line_s = time.monotonic()
        print(text, flush=True)


def _gateway_config(path: Path, modem_port: str, broker_port: int) -> None:
    path.write_text(
        f"""# The demo gateway: embedded defaults, plus where the emulated modem and broker are.
[vehicle]
id = "{VEHICLE}"

[uplink]
enabled = true
transport = "modem"
protocol = "mqtt"

[uplink.modem]
port = "{modem_port}"
apn = "internet"

[uplink.mqtt]
host = "localhost"
port = {broker_port}
""",
        encoding="utf-8",
    )


def run_system_demo(args: argparse.Namespace) -> int:
    from gyrogate.bench.mqtt_broker import free_port, run_broker
    from gyrogate.cli import main as cli_main
    from gyrogate.errors import UsageError
    from gyrogate.sim.leon_g100 import LeonEmulator

    if args.minutes <= 0 or args.speed <= 0:
        raise UsageError("--minutes and --speed must be positive")
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    recording = out / "recording"
    fleet_db = out / "fleet.db"
    duration_s = args.minutes * 60.0
    print(
        f"gyrogate demo: {args.minutes:g} simulated minutes of the {SCENARIO} drive at "
        f"{args.speed:g}x, everything under {out}/"
    )
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    password_file = out / "operator-password"
    api_token = _register_vehicle(fleet_db, password_file)
    with run_broker() as broker, contextlib.ExitStack() as stack:
        print(f"  MQTT broker: {broker.kind} on {broker.host}:{broker.port}")
        http_port = free_port()
        fleet_log = stack.enter_context(open(out / "fleet.log", "w"))
        fleet = subprocess.Popen(
            [
                *_gyrogate(),
                "fleet",
                "serve",
                "--db",
                str(fleet_db),
                "--mqtt",
                f"{broker.host}:{broker.port}",
                "--http",
                f"127.0.0.1:{http_port}",
                "--workers",
                "1",
            ],
            stdout=fleet_log,
            stderr=subprocess.STDOUT,
            env=env,
        )
        stack.callback(_stop, fleet)
        base = f"http://127.0.0.1:{http_port}"
        _wait_http(f"{base}/healthz", 60.0, fleet)
        print(f"  fleet server: {base}/live (database {fleet_db})")
        print(f"    sign in as {DEMO_OPERATOR}, the password is in {password_file}")
        modem = stack.enter_context(LeonEmulator())
        print(f"  LEON-G100 emulator on {modem.port} (GPRS: ~27 kbit/s up, 0.5-1 s round trip)")
        config = out / "gateway.toml"
        _gateway_config(config, modem.port, broker.port)
        daemon_log = stack.enter_context(open(out / "daemon.log", "w"))
        daemon = subprocess.Popen(
            [
                *_gyrogate(),
                "run",
                "--sim",
                SCENARIO,
                "--sim-config",
                str(config),
                "--data-dir",
                str(recording),
                "--speed",
                str(args.speed),
                "--duration",
                str(duration_s),
                "--drain-s",
                "120",
                "--quiet",
            ],
            stdout=daemon_log,
            stderr=subprocess.STDOUT,
            env=env,
        )
        stack.callback(_stop, daemon)
        print(f"  daemon: gyrogate run --sim {SCENARIO} (log {out / 'daemon.log'})")
        t0 = time.monotonic()
        while daemon.poll() is None:
            time.sleep(1.0)
            st = _status(recording)
            est = st.get("estimate", {})
            acq = st.get("acquisition", {})
            heading = est.get("heading_deg")
            stored, _ = _fleet_rows(fleet_db)
            _line(
                f"[{time.monotonic() - t0:5.0f} s] drive {st.get('sensor_time_s') or 0:5.0f} s"
                f" | {acq.get('rate_hz') or 0:5.1f} Hz, missed {acq.get('missed', 0)}"
                f" | heading {'-' if heading is None else f'{heading:5.1f}'} deg"
                f" | outbox {st.get('outbox', {}).get('backlog', 0)}"
                f" | uplink {st.get('uplink', {}).get('modem', {}).get('state', '-')}"
                f" | fleet rows {stored}"
            )
        _line(f"daemon finished (exit {daemon.returncode})", final=True)
        time.sleep(2.0)  # the fleet worker commits its last batch
        stored, distinct = _fleet_rows(fleet_db)
        latest = None
        url = f"{base}/api/v1/vehicles/{VEHICLE}/latest"
        query = urllib.request.Request(url, headers={"Authorization": f"Bearer {api_token}"})
        with (
            contextlib.suppress(OSError, ValueError),
            urllib.request.urlopen(query, timeout=5) as r,
        ):
            latest = json.loads(r.read())
    if daemon.returncode != 0:
        print(f"the daemon failed: see {out / 'daemon.log'}", file=sys.stderr)
        return 1

    final = _status(recording)
    made = final.get("outbox", {}).get("records_written")
    print(
        f"\nfleet: {stored} records stored for {VEHICLE} ({distinct} distinct seq)"
        + (f", {made} made by the gateway" if made else "")
    )
    if latest:
        print(
            f"  latest: seq {latest.get('seq')} at {latest.get('t')}, heading "
            f"{latest.get('heading_deg')} deg, {latest.get('speed_mps')} m/s"
        )
    csv_dir = out / "csv"
    quiet = ["--log-level", "warning"]
    cli_main([*quiet, "export", "--data-dir", str(recording), "--out", str(csv_dir)])
    # The raw magnetometer carries the car's iron: fit it from the drive itself when the
    # drive turned enough (`calibrate mag` refuses otherwise, and says why).
    cal = out / "mag-cal.json"
    imu_csv = str(csv_dir / "imu.csv")
    calibrated = cli_main([*quiet, "calibrate", "mag", "--imu", imu_csv, "--out", str(cal)]) == 0
    declination = final.get("estimate", {}).get("declination_deg")
    report = out / "report.png"
    cli_main(
        [
            *quiet,
            "report",
            "--imu",
            imu_csv,
            "--gps",
            str(csv_dir / "gps.csv"),
            *(["--mag-cal", str(cal)] if calibrated else []),
            *(["--declination", f"{declination:.3f}"] if declination is not None else []),
            "--title",
            f"gyrogate demo: what the daemon recorded ({SCENARIO} at {args.speed:g}x)",
            "--out",
            str(report),
        ]
    )
    print("\nwhere things are:")
    print(f"  report:    {report}")
    print(f"  recording: {recording}  (gyrogate status --data-dir {recording})")
    print(f"  fleet:     {fleet_db}; to see its live page:")
    print(f"             gyrogate fleet serve --db {fleet_db} --mqtt '' --http 127.0.0.1:8080")
    print(f"             then open http://127.0.0.1:8080/live ({DEMO_OPERATOR}, {password_file})")
    return 0


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
