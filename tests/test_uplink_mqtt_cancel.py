"""A send whose waiter is cancelled (the pump stopping, a drive's end) before its PUBACK: when
the connection is lost after that, nothing is left for asyncio to report as "Future
exception was never retrieved". The broker is a real TCP server speaking just enough MQTT v5
(CONNACK, then silence: no PUBACK ever)."""

from __future__ import annotations

import asyncio
import gc
import sys
from pathlib import Path

from gyrogate.uplink.mqtt import MqttPublisher
from gyrogate.uplink.settings import MqttSettings

sys.path.insert(0, str(Path(__file__).parent))
from test_uplink_mqtt import until

CONNACK_V5 = b"\x20\x03\x00\x00\x00"  # session not present, success, no properties


async def _silent_broker() -> tuple[asyncio.Server, list[asyncio.StreamWriter]]:
    writers: list[asyncio.StreamWriter] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writers.append(writer)
        await reader.read(1)  # the CONNECT's first byte
        writer.write(CONNACK_V5)
        await writer.drain()
        while await reader.read(4096):
            pass  # PUBLISHes read, never acknowledged

    return await asyncio.start_server(handle, "127.0.0.1", 0), writers


def test_a_cancelled_send_leaves_no_unretrieved_exception() -> None:
    reported: list[dict] = []

    async def main() -> None:
        asyncio.get_running_loop().set_exception_handler(lambda _l, ctx: reported.append(ctx))
        server, writers = await _silent_broker()
        port = server.sockets[0].getsockname()[1]
        pub = MqttPublisher(
            "car-001",
            MqttSettings(host="127.0.0.1", port=port, protocol="5"),
            goodbye_timeout_s=0.1,  # the silent broker never acknowledges the goodbye either
            reconnect_initial_s=30.0,  # one connection in this test
        )
        run = asyncio.ensure_future(pub.run())
        try:
            assert await until(pub.ready, 20.0), pub.status()
            send = asyncio.ensure_future(pub.send_events(b"[]"))
            assert await until(lambda: pub.status()["in_flight"] >= 1, 20.0), pub.status()
            send.cancel()
            await asyncio.gather(send, return_exceptions=True)
            for w in writers:  # the connection is lost
                w.close()
            assert await until(lambda: not pub.ready(), 20.0)
            gc.collect()
            await asyncio.sleep(0)
        finally:
            run.cancel()
            await asyncio.gather(run, return_exceptions=True)
            server.close()
        gc.collect()

    asyncio.run(main())
    gc.collect()
    never_retrieved = [c for c in reported if "never retrieved" in c.get("message", "")]
    assert never_retrieved == []
