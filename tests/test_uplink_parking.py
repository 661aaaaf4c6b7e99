"""Records the fleet refuses are parked in the outbox with the reason, never deleted as
delivered: checked against the fleet's own rules before an MQTT publish (a PUBACK says
nothing about the fleet), and parked one by one from the fleet's HTTP answer."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import time

import pytest

from gyrogate.bench.uplink_rig import Subscriber, make_record
from gyrogate.record_rules import RecordInvalid, check_record
from gyrogate.storage import BlockStore
from gyrogate.storage.recording import database_path
from gyrogate.uplink.service import UplinkService
from gyrogate.uplink.settings import HttpSettings, MqttSettings, PumpSettings, UplinkSettings
from tests._broker import mqtt_broker  # noqa: F401
from tests.test_uplink_mqtt import until as _until

PUMP = PumpSettings(idle_s=0.05, retry_initial_s=0.05, retry_max_s=0.2, ack_timeout_s=10.0)


def _http(base: str, token: str) -> UplinkSettings:
    return UplinkSettings(
        transport="direct",
        protocol="http",
        http=HttpSettings(url=f"{base}/api/v1/records", token=token, timeout_s=10.0),
        pump=PUMP,
    )


def mqtt_direct(broker) -> UplinkSettings:
    """MQTT to `broker` over the OS network, with the fast pump."""
    return UplinkSettings(
        transport="direct",
        protocol="mqtt",
        mqtt=MqttSettings(host=broker.host, port=broker.port),
        pump=PUMP,
    )


def _parked(store: BlockStore) -> dict[tuple[str, int], str]:
    return {
        e.record.key: e.last_error for e in store.outbox_peek(1000, include_parked=True) if e.parked
    }


def _fill(store: BlockStore) -> dict[str, list]:
    good = [store.add_heading_record(make_record(i)) for i in range(3)]
    bad = {
        "bad_vehicle": store.add_heading_record(make_record(10, vehicle="car 001!")),
        "vehicle_mismatch": store.add_heading_record(make_record(11, vehicle="car-002")),
        "out_of_range": store.add_heading_record(
            dataclasses.replace(make_record(12), heading_deg=400.0)
        ),
        "bad_time": store.add_heading_record(make_record(13, t_unix_s=1e9)),  # 2001
    }
    return {"good": good, **{k: [v] for k, v in bad.items()}}


def test_mqtt_parks_what_the_fleet_would_refuse_and_sends_the_rest(
    tmp_path,
    mqtt_broker,  # noqa: F811
):
    sub = Subscriber(mqtt_broker.host, mqtt_broker.port)
    settings = mqtt_direct(mqtt_broker)
    with BlockStore.open(tmp_path / "gw.db") as store:
        records = _fill(store)
        good = {r.key for r in records["good"]}

        async def main() -> dict:
            async with UplinkService(store, settings, "car-001") as up:
                # live offers go through the same check as the backlog
                up.offer(records["bad_vehicle"][0])
                assert await _until(lambda: store.outbox_count(include_parked=False) == 0, 30)
                assert await _until(lambda: len(sub.records()) >= len(good), 10)
                return up.status()

        status = asyncio.run(main())
        parked = _parked(store)
        total, reasons = store.outbox_parked()
    sub.close()
    received = {(r["vehicle"], r["seq"]) for _, r in sub.records()}
    assert received == good  # nothing the fleet would refuse went out
    assert set(parked) == {r.key for k, rs in records.items() if k != "good" for r in rs}
    for reason, (rec,) in ((k, v) for k, v in records.items() if k != "good"):
        assert parked[rec.key].startswith(f"{reason}: "), (reason, parked[rec.key])
    assert total == 4 and sum(n for _, n in reasons) == 4
    pump = status["pump"]
    assert pump["records_invalid"] == 4 and pump["records_parked"] == 4
    assert pump["parked_reasons"] == {
        "bad_vehicle": 1,
        "vehicle_mismatch": 1,
        "out_of_range": 1,
        "bad_time": 1,
    }


@pytest.fixture
def fleet_http(tmp_path):
    from gyrogate.fleet.db import FleetDB
    from tests._fleet_server import running_server

    db = FleetDB.open(str(tmp_path / "fleet.db"))
    token = db.add_vehicle("car-001")
    with running_server(db) as base:
        yield base, token, db
    db.close()


def _fleet_rows(db) -> set[tuple[str, int]]:
    from sqlalchemy import text

    with db.engine.connect() as conn:
        return {tuple(r) for r in conn.execute(text("SELECT vehicle, seq FROM headings")).all()}


def test_http_parks_each_record_the_fleet_rejects_with_its_reason(tmp_path, fleet_http):
    base, token, db = fleet_http
    settings = _http(base, token)
    with BlockStore.open(tmp_path / "gw.db") as store:
        good = [store.add_heading_record(make_record(i)) for i in range(3)]
        # Valid by the gateway's check (no topic vehicle over HTTP, no clock bound), refused
        # by the fleet: another vehicle than the token's, a time a day ahead of its clock.
        other = store.add_heading_record(make_record(20, vehicle="car-002"))
        future = store.add_heading_record(make_record(21, t_unix_s=time.time() + 86400))

        async def main() -> dict:
            async with UplinkService(store, settings, "car-001") as up:
                assert await _until(lambda: store.outbox_count(include_parked=False) == 0, 30)
                return up.status()

        status = asyncio.run(main())
        parked = _parked(store)
        left = store.outbox_count()
    assert _fleet_rows(db) == {r.key for r in good}
    assert set(parked) == {other.key, future.key}
    assert parked[other.key].startswith("vehicle_mismatch: ")
    assert parked[future.key].startswith("bad_time: ")
    assert left == 2  # the accepted ones are gone, the refused ones kept
    assert status["pump"]["records_acked"] == 3
    assert status["pump"]["parked_reasons"] == {"vehicle_mismatch": 1, "bad_time": 1}


def test_http_whole_batch_refused_parks_each_with_the_fleets_reason(tmp_path, fleet_http):
    base, token, _db = fleet_http
    settings = _http(base, token)
    with BlockStore.open(tmp_path / "gw.db") as store:
        rec = store.add_heading_record(make_record(1, vehicle="car-002"))

        async def main() -> None:
            async with UplinkService(store, settings, "car-001"):
                assert await _until(lambda: store.outbox_count(include_parked=False) == 0, 30)

        asyncio.run(main())
        parked = _parked(store)
    assert parked[rec.key].startswith("vehicle_mismatch: record of 'car-002'")


def test_the_rules_are_those_the_fleet_applies():
    """The gateway's check and the fleet's ingest agree on every record of a sample."""
    from gyrogate.fleet.schema import validate_batch

    base = make_record(1).to_wire() | {"seq": 1}
    variants = [
        base,
        base | {"vehicle": "car 001!"},
        base | {"vehicle": "x" * 65},
        base | {"heading_deg": 360.0},
        base | {"pitch_deg": -90.5},
        base | {"gyro_bias_dps": [0.0, 501.0, 0.0]},
        base | {"method": "Fused"},
        base | {"t": "2009-12-31T23:59:59.000Z"},
        base | {"t": "2026-01-01T00:00:00.000+01:00"},
        base | {"seq": -1},
        base | {"v": 2},
        base | {"mag_ok": 1},
        {k: v for k, v in base.items() if k != "lat"},
    ]
    for obj in variants:
        fleet = validate_batch(json.dumps([obj]), "car-001")
        try:
            check_record(obj, expected_vehicle="car-001")
            ours = None
        except RecordInvalid as exc:
            ours = exc.reason
        theirs = fleet.rejects[0].reason if fleet.rejects else None
        assert ours == theirs, obj


@pytest.mark.slow
def test_the_daemon_shows_what_the_fleet_refused_in_status(tmp_path):
    """A token of another vehicle: the fleet refuses every record (vehicle_mismatch, 422);
    they stay in the outbox, and `gyrogate status` says how many and why."""
    import subprocess
    import sys

    from gyrogate.fleet.db import FleetDB
    from tests._fleet_server import running_server
    from tests.test_daemon_wiring import PUMP, run_daemon, secret_file, status_of

    db = FleetDB.open(str(tmp_path / "fleet.db"))
    token_file = secret_file(tmp_path, "http-token", db.add_vehicle("car-002"))
    try:
        with running_server(db) as base:
            config = (
                '[uplink]\nenabled = true\ntransport = "direct"\nprotocol = "http"\n'
                f'[uplink.http]\nurl = "{base}/api/v1/records"\n'
                f'token = "file:{token_file}"\ntimeout_s = 5.0\n' + PUMP
            )
            args = ("--speed", "10", "--duration", "20", "--drain-s", "30")
            proc, data = run_daemon(tmp_path, config, *args)
        assert not _fleet_rows(db)
    finally:
        db.close()
    assert proc.returncode == 0, proc.stderr[-3000:]
    with BlockStore.open(database_path(data), read_only=True) as store:
        stored = len(store.heading_records())
        parked = _parked(store)
    assert stored >= 10 and len(parked) == stored  # every record kept, none deleted
    assert all(r.startswith("vehicle_mismatch: record of 'car-001'") for r in parked.values())
    st = status_of(data)
    assert st["outbox"]["parked"] == stored and st["outbox"]["backlog"] == stored
    text = subprocess.run(
        [sys.executable, "-m", "gyrogate", "status", "--data-dir", str(data)],
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout
    assert "parked (refused, kept: " in text and "x vehicle_mismatch: record of" in text
