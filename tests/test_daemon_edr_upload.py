"""The daemon uploads its crash window: GatewayService in-process on events5's emulators (the
ADIS16405 emulator with the scenario's minor collision), its uplink direct to a real
mosquitto, a real fleet ingest worker on SQLite. The window the service froze goes up as
summary and chunks, the fleet stores it whole and acknowledges it, and the daemon's
recorder marks it acknowledged: in the file, in status and in `gyrogate edr list`."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from pathlib import Path

import pytest

from gyrogate.app.config import GatewaySettings
from gyrogate.app.sim_devices import open_sim_devices
from gyrogate.cli import main
from gyrogate.daemon.sdnotify import Notifier
from gyrogate.daemon.service import GatewayService
from gyrogate.fleet.edr import EdrFleetStore
from gyrogate.storage.edr import EdrSettings, EdrStore, edr_path
from gyrogate.storage.recording import database_path
from gyrogate.uplink.settings import MqttSettings, PumpSettings, UplinkSettings
from tests._broker import mqtt_broker  # noqa: F401
from tests.test_edr_upload import _fleet

COLLISION_T_S = 192.0  # events5: the minor collision (5 g for 80 ms)
VEHICLE = "car-201"


@pytest.mark.slow
def test_the_daemon_uploads_its_window_and_the_fleet_acknowledges_it(
    tmp_path: Path,
    mqtt_broker,  # noqa: F811
    capsys,
) -> None:
    if mqtt_broker.kind != "mosquitto":
        pytest.skip("needs mosquitto (MQTT v5: the fleet's retained command)")
    fleet, _, worker = _fleet(tmp_path, mqtt_broker, VEHICLE, "edr-daemon")
    uplink = UplinkSettings(
        transport="direct",
        protocol="mqtt",
        mqtt=MqttSettings(host=mqtt_broker.host, port=mqtt_broker.port, keepalive_s=30),
        pump=PumpSettings(edr_poll_s=0.2, retry_max_s=2.0),
    )
    base = GatewaySettings(edr=EdrSettings(pre_s=2.0, post_s=2.0), uplink=uplink)
    settings = dataclasses.replace(base, vehicle=dataclasses.replace(base.vehicle, id=VEHICLE))
    data = tmp_path / "car"
    data.mkdir()
    svc = GatewayService(
        settings,
        lambda: open_sim_devices(settings, "events5", speed=1.0, start_s=COLLISION_T_S - 4.0),
        data_dir=data,
        run_dir=data,
        notifier=Notifier(""),
        mode="sim",
    )

    def acks() -> int:
        up = svc.status().get("uplink") or {}
        return ((up.get("publisher") or {}).get("commands") or {}).get("edr_acks", 0)

    async def run() -> dict:
        async with svc:
            # no duration: the run ends once the fleet's acknowledgement was applied
            deadline = time.monotonic() + 180.0
            while acks() < 1 and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            status = svc.status()
            svc.request_stop()
            await svc.wait_stopped()
        return status

    try:
        status = asyncio.run(run())
    finally:
        worker.stop()
    edr = status["uplink"]["pump"]["edr"]
    assert status["uplink"]["publisher"]["commands"]["edr_acks"] == 1, edr
    assert edr["summaries_acked"] == 1 and edr["chunks_acked"] >= 1
    store = EdrStore.open(edr_path(database_path(data)), read_only=True)
    try:
        (win,) = store.windows()
        assert win.acknowledged and win.state == "complete"
        raw = store.raw_blocks(win.id, 0, 10_000)
    finally:
        store.close()
    assert EdrFleetStore(fleet.engine).blocks(VEHICLE, win.id) == raw
    assert main(["edr", "list", "--db", str(database_path(data))]) == 0
    row = capsys.readouterr().out.splitlines()[2].split()
    assert row[-1] == "yes" and row[-3] == f"{edr['chunks_acked']}/{edr['chunks_acked']}"
    assert row[-2] == "0"  # no block found corrupt
    fleet.close()
