"""The CBOR uplink end to end: the gateway's UplinkService over the LEON-G100 emulator into a
real mosquitto and the fleet's real MQTT ingest, the HTTP publisher into the real fleet app,
both encodings side by side, several records per message, and the fleet's one decoding
place for both (fleet.wire_decode)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import serial

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_broker import running_broker
from _fleet_records import wait_for
from _fleet_server import operator_headers, running_server

from gyrogate.bench.uplink_rig import make_record, rig_settings
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.mqtt_ingest import MqttIngestWorker
from gyrogate.fleet.settings import FleetSettings
from gyrogate.fleet.wire_decode import validate_payload, with_encodings
from gyrogate.sim.leon_g100 import LeonEmulator
from gyrogate.storage import BlockStore
from gyrogate.uplink.service import UplinkService
from gyrogate.uplink.settings import HttpSettings, UplinkSettings
from gyrogate.uplink.wire import encode_batch, encode_payload, encode_record
from gyrogate.wire_cbor import encode_batch as cbor_batch

FAST_LINK = {"rtt_min_s": 0.05, "rtt_max_s": 0.1, "up_bps": 200_000.0, "down_bps": 400_000.0}


def stored(n: int, vehicle: str = "car-001", method: str = "fused"):
    t0 = time.time() - n
    return [
        dataclasses.replace(make_record(i, vehicle, t0 + i), seq=i + 1, method=method)
        for i in range(n)
    ]


def test_the_fleet_decodes_both_encodings_in_one_place():
    recs = stored(5)
    as_json = encode_batch([encode_record(r) for r in recs])
    as_cbor = cbor_batch([r.to_wire() for r in recs])
    assert len(as_cbor) * 5 < len(as_json)
    enc_j, rj = validate_payload(as_json, "car-001")
    enc_c, rc = validate_payload(as_cbor, "car-001")
    assert (enc_j, enc_c) == ("json", "cbor")
    assert not rj.rejects and not rc.rejects
    assert [r["seq"] for r in rc.rows] == [r["seq"] for r in rj.rows] == [1, 2, 3, 4, 5]
    # The topic's (token's) vehicle is checked on the decoded records, per record.
    _, other = validate_payload(as_cbor, "car-002")
    assert [(r.reason, r.index) for r in other.rejects] == [
        ("vehicle_mismatch", i) for i in range(5)
    ]
    # Bytes that look like a CBOR batch but are not one: refused whole, with the reason.
    _, bad = validate_payload(b"\x86\x01" + b"\xff" * 20, "car-001")
    assert [r.reason for r in bad.rejects] == ["bad_envelope"]
    assert bad.rejects[0].index is None and "CBOR batch" in bad.rejects[0].detail


def test_a_batch_cbor_cannot_carry_goes_as_json():
    recs = stored(3)
    json_payload = encode_batch([encode_record(r) for r in recs])
    assert encode_payload(recs, json_payload, "cbor")[1] == "cbor"
    mixed = [recs[0], dataclasses.replace(recs[1], method="median")]
    assert encode_payload(mixed, json_payload, "cbor") == (json_payload, "json")
    assert encode_payload(recs, json_payload, "json") == (json_payload, "json")


def run_uplink(store, settings, until_empty_s: float = 30.0) -> dict:
    async def main():
        with LeonEmulator(**FAST_LINK) as emu:
            port = serial.Serial(emu.port, 115200, timeout=0)
            try:
                async with UplinkService(store, settings, "car-001", serial_port=port) as up:
                    deadline = time.monotonic() + until_empty_s
                    while store.outbox_count() and time.monotonic() < deadline:
                        await asyncio.sleep(0.05)
                    return up.status()
            finally:
                port.close()

    return asyncio.run(main())


@pytest.mark.slow
def test_cbor_over_the_modem_into_the_fleet_ingest_with_a_topic_alias(tmp_path):
    db = FleetDB.open(str(tmp_path / "fleet.db"))
    db.register_vehicles(["car-001"])
    with running_broker() as broker:
        fleet = dataclasses.replace(FleetSettings(), mqtt=broker.address, group="cbor")
        worker = MqttIngestWorker(db, fleet, "cbor-worker")
        worker.start()
        try:
            assert worker.subscribed.wait(10)
            settings = rig_settings(broker.host, broker.port, encoding="cbor")
            with BlockStore.open(tmp_path / "gw.db") as store:
                sent = [store.add_heading_record(make_record(i)) for i in range(40)]
                status = run_uplink(store, settings)
                assert store.outbox_count() == 0, status
            wait_for(lambda: db.count() == 40, what="40 records in the fleet")
        finally:
            worker.stop()
    pub = status["publisher"]
    assert pub["encoding"] == "cbor" and pub["batches_by_encoding"] == {"cbor": pub["publishes"]}
    assert pub["publishes"] < 40  # the backlog went several records to a message
    if pub["protocol"] == "5" and broker.kind == "mosquitto":
        assert pub["topic_alias"]  # mosquitto grants 10 aliases by default
    rows = {r["seq"]: r for r in db.track("car-001", None, None)}
    assert sorted(rows) == [r.seq for r in sent]
    for r in sent:
        assert abs(rows[r.seq]["heading_deg"] - r.heading_deg) <= 0.005
    (info,) = with_encodings(db, db.vehicles())
    assert info["vehicle"] == "car-001" and info["encoding"] == "cbor"
    db.close()


@pytest.mark.slow
def test_http_cbor_and_json_vehicles_into_the_fleet_app(tmp_path):
    db = FleetDB.open(str(tmp_path / "fleet.db"))
    tokens = {v: db.add_vehicle(v) for v in ("car-001", "car-002")}
    with running_server(db) as url:
        for vehicle, encoding in (("car-001", "cbor"), ("car-002", "json")):
            settings = UplinkSettings(
                transport="direct",
                protocol="http",
                encoding=encoding,
                http=HttpSettings(url=f"{url}/api/v1/records", token=tokens[vehicle]),
                pump=rig_settings("", 0).pump,
            )
            with BlockStore.open(tmp_path / f"{vehicle}.db") as store:
                for i in range(12):
                    store.add_heading_record(make_record(i, vehicle))

                async def main(store=store, settings=settings, vehicle=vehicle):
                    async with UplinkService(store, settings, vehicle) as up:
                        deadline = time.monotonic() + 20
                        while store.outbox_count() and time.monotonic() < deadline:
                            await asyncio.sleep(0.05)
                        return up.status()

                status = asyncio.run(main())
                assert store.outbox_count() == 0, status
            assert status["publisher"]["batches_by_encoding"].keys() == {encoding}
        req = urllib.request.Request(f"{url}/api/v1/vehicles", headers=operator_headers(db))
        with urllib.request.urlopen(req, timeout=10) as resp:
            vehicles = {v["vehicle"]: v for v in json.loads(resp.read())}
    assert vehicles["car-001"]["encoding"] == "cbor"
    assert vehicles["car-002"]["encoding"] == "json"
    assert db.count() == 24
    db.close()
