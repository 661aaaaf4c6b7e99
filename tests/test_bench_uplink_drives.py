"""The rig of `gyrogate bench uplink --drives`: scheduled records over the LEON-G100 emulator
into a TLS mosquitto, several to a message when they may wait, everything billed counted."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from gyrogate.bench.mqtt_broker import run_broker
from gyrogate.bench.pki import make_pki
from gyrogate.bench.uplink import UP_BPS, PhasedClock
from gyrogate.bench.uplink_rig import drive, make_record, rig_settings
from gyrogate.sim.leon_g100 import TCP_IP_HEADER_BYTES
from gyrogate.storage import BlockStore
from gyrogate.uplink.settings import MqttSettings


def run(tmp_path, pki, broker, age_s: float):
    mqtt = MqttSettings(host="localhost", port=broker.port, tls=True, ca_file=str(pki.ca_file))
    settings = rig_settings("", 0, mqtt, encoding="cbor", max_batch_age_s=age_s)
    t0 = 1_700_000_000.0
    schedule = [(float(i), dataclasses.replace(make_record(i, t_unix_s=t0 + i))) for i in range(20)]
    with BlockStore.open(tmp_path / f"gw-{age_s}.db") as store:
        return asyncio.run(
            drive(
                store,
                broker.host,
                broker.port,
                drive_s=20.0,
                emulator_kwargs={"seed": 1, "up_bps": UP_BPS},
                clock=PhasedClock(10.0),
                settings=settings,
                drain_timeout_s=30.0,
                schedule=schedule,
            )
        )


@pytest.mark.slow
def test_batched_by_age_costs_fewer_billed_bytes_and_loses_nothing(tmp_path):
    pki = make_pki(tmp_path / "pki")
    with run_broker(tls_cert_key=(str(pki.cert_file), str(pki.key_file))) as broker:
        each = run(tmp_path, pki, broker, 0.0)
        batched = run(tmp_path, pki, broker, 4.0)
    for r in (each, batched):
        assert r.lost == [] and r.duplicates == 0 and r.outbox_left == 0
        assert sorted(r.decoded) == r.produced
        assert r.status["publisher"]["batches_by_encoding"].keys() == {"cbor"}
        # the connection's own segments and the TLS handshake are billed too
        assert r.emulator.down_wire_bytes > 3 * TCP_IP_HEADER_BYTES + 1000
    assert batched.status["publisher"]["publishes"] < each.status["publisher"]["publishes"]
    billed = [r.emulator.up_wire_bytes + r.emulator.down_wire_bytes for r in (each, batched)]
    assert billed[1] < billed[0]
