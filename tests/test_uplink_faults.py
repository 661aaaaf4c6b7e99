"""Simulated drives through every modem fault: every record delivered, none lost, the service
still running. The emulator's clock runs `SPEED` times faster than real time (link delays and
fault windows scale with it; the driver's own timeouts stay in real seconds)."""

from __future__ import annotations

import asyncio

import pytest

from gyrogate.bench.uplink_rig import drive
from gyrogate.sim.clock import ScaledClock
from gyrogate.sim.leon_g100 import LeonFault
from gyrogate.storage import BlockStore
from tests._broker import mqtt_broker  # noqa: F401

SPEED = 10.0
FAULT_AT_S = 40.0
FAULT_FOR_S = 40.0

FAULTS = {
    "no_sim": LeonFault(FAULT_AT_S, "no_sim", FAULT_FOR_S),
    "registration_lost": LeonFault(FAULT_AT_S, "registration_lost", FAULT_FOR_S),
    "pdp_dropped": LeonFault(FAULT_AT_S, "pdp_dropped"),
    "socket_closed": LeonFault(FAULT_AT_S, "socket_closed"),
    "error_replies": LeonFault(FAULT_AT_S, "error_replies", FAULT_FOR_S),
    "no_reply": LeonFault(FAULT_AT_S, "no_reply", FAULT_FOR_S),
    "garbage": LeonFault(FAULT_AT_S, "garbage", n_bytes=300),
    "reset": LeonFault(FAULT_AT_S, "reset"),
}
FAST = {"pdp_dropped", "garbage"}


def _run(tmp_path, broker, fault: LeonFault, drive_s: float):
    clock = ScaledClock(SPEED)
    with BlockStore.open(tmp_path / "gw.db") as store:
        result = asyncio.run(
            drive(
                store,
                broker.host,
                broker.port,
                drive_s=drive_s,
                clock=clock,
                emulator_kwargs={"faults": [fault], "seed": 3},
                drain_timeout_s=60.0,
            )
        )
    return result


@pytest.mark.parametrize(
    "name",
    [pytest.param(n, marks=() if n in FAST else pytest.mark.field) for n in FAULTS],
)
def test_drive_through_fault_delivers_everything(tmp_path, mqtt_broker, name):  # noqa: F811
    # 5 simulated minutes for the slow set, 2 for the fast one
    drive_s = 120.0 if name in FAST else 300.0
    result = _run(tmp_path, mqtt_broker, FAULTS[name], drive_s)
    assert len(result.produced) == int(drive_s) + 1
    assert result.lost == [], (result.lost[:10], result.status)
    assert result.outbox_left == 0
    assert result.service_alive, result.status
    # Duplicates only from acknowledgements lost with the link: at most what was in flight.
    assert result.duplicates <= 40, result.status
    assert result.emulator.faults == 1
    modem = result.status["modem"]
    assert modem["state"] == "online"
    if name in ("pdp_dropped", "registration_lost", "no_sim"):
        assert modem["pdp_drops"] + modem["registrations_lost"] >= 1
    if name == "garbage":
        assert result.emulator.garbage_bytes_injected == 300
