"""Driver -> emulator on a pty -> real TCP -> real broker -> subscriber, byte for byte."""

from __future__ import annotations

import asyncio
import json
import time

import pytest
import serial

from gyrogate.bench.uplink_rig import Subscriber, make_record, rig_settings
from gyrogate.sim.leon_g100 import LeonEmulator
from gyrogate.storage import BlockStore
from gyrogate.uplink.service import UplinkService
from gyrogate.uplink.wire import encode_batch, encode_record
from tests._broker import mqtt_broker  # noqa: F401

FAST_LINK = {"rtt_min_s": 0.05, "rtt_max_s": 0.1, "up_bps": 200_000.0, "down_bps": 400_000.0}


async def _until(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        await asyncio.sleep(0.05)
    return pred()


def test_records_arrive_byte_for_byte_with_status_and_will(tmp_path, mqtt_broker):  # noqa: F811
    sub = Subscriber(mqtt_broker.host, mqtt_broker.port)
    store = BlockStore.open(tmp_path / "gw.db")
    stored = [store.add_heading_record(make_record(i)) for i in range(5)]
    settings = rig_settings(mqtt_broker.host, mqtt_broker.port)

    async def main() -> tuple[dict, object]:
        with LeonEmulator(**FAST_LINK) as emu:
            port = serial.Serial(emu.port, 115200, timeout=0)
            async with UplinkService(store, settings, "car-001", serial_port=port) as up:
                assert await _until(lambda: len(set(sub.seqs())) >= 5, 20), up.status()
                live = store.add_heading_record(make_record(99))
                up.offer(live)
                assert await _until(lambda: live.seq in sub.seqs(), 10), up.status()
                assert await _until(lambda: store.outbox_count() == 0, 5)
                status = up.status()
            port.close()
        return status, live

    status, live = asyncio.run(main())
    try:
        assert status["modem"]["state"] == "online"
        assert status["publisher"]["protocol"] == ("5" if mqtt_broker.mqtt5 else "3.1.1")
        # The backlog went as one batch (within the byte budget), byte for byte the encoding.
        payloads = [p for _, _, p in sub.messages]
        assert payloads[0] == encode_batch([encode_record(r) for r in stored])
        assert json.loads(payloads[-1]) == [live.to_wire()]
        assert sorted(sub.seqs()) == [r.seq for r in stored] + [live.seq]
        # online on connect, offline from the goodbye on close; retained
        assert await_status(sub, "car-001") is False
    finally:
        sub.close()
        store.close()


def await_status(sub: Subscriber, vehicle: str, timeout_s: float = 5.0) -> bool | None:
    deadline = time.monotonic() + timeout_s
    topic = f"gyrogate/v1/{vehicle}/status"
    while time.monotonic() < deadline:
        raw = sub.status.get(topic)
        if raw is not None and not json.loads(raw)["online"]:
            return False
        time.sleep(0.05)
    raw = sub.status.get(topic)
    return None if raw is None else json.loads(raw)["online"]


@pytest.mark.parametrize("payload_kind", ["binary"])
def test_socket_payload_with_quotes_cr_lf_nul_survives_the_modem(payload_kind):
    import socket
    import threading

    from gyrogate.drivers.leon_g100.engine import AtEngine
    from gyrogate.drivers.leon_g100.modem import Modem, ModemConfig
    from gyrogate.drivers.leon_g100.sockets import ModemSockets

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()

    def echo() -> None:
        conn, _ = srv.accept()
        while data := conn.recv(4096):
            conn.sendall(data)
        conn.close()

    threading.Thread(target=echo, daemon=True).start()
    payload = (b'"\r\n\x00@OK\r\n+UUSORD: 0,5\r\n' + bytes(range(256))) * 12  # > 1024: chunked

    async def main() -> bytes:
        with LeonEmulator(**FAST_LINK, tx_buffer_bytes=1500) as emu:
            port = serial.Serial(emu.port, 115200, timeout=0)
            engine = AtEngine(port)
            await engine.start()
            sockets = ModemSockets(engine)
            modem = Modem(engine, sockets, ModemConfig(poll_s=5.0))
            task = asyncio.create_task(modem.run())
            assert await modem.wait_online(10)
            s = await sockets.open("localhost", srv.getsockname()[1])
            await s.write(payload)
            got = b""
            while len(got) < len(payload):
                got += await asyncio.wait_for(s.read(), 10)
            await s.close()
            assert sockets.stats.partial_writes > 0  # the modem's buffer pushed back
            assert sockets.status()["keepalive"] is True
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await engine.close()
            port.close()
            return got

    assert asyncio.run(main()) == payload
    srv.close()
