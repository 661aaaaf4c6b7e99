"""The uplink keeps its tasks alive: a pump ended by an unexpected error is started again and
the records still arrive; the pump's outbox calls go where the caller says the store lives."""

from __future__ import annotations

import asyncio
import threading

from gyrogate.bench.uplink_rig import Subscriber, make_record
from gyrogate.storage import BlockStore
from gyrogate.uplink.service import UplinkService
from tests._broker import mqtt_broker  # noqa: F401
from tests.test_uplink_mqtt import until
from tests.test_uplink_parking import mqtt_direct


class _Once:
    def __init__(self) -> None:
        self.fired = False


def test_a_pump_killed_by_a_publisher_bug_is_restarted_and_records_arrive(
    tmp_path,
    mqtt_broker,  # noqa: F811
):
    sub = Subscriber(mqtt_broker.host, mqtt_broker.port)
    settings = mqtt_direct(mqtt_broker)
    outbox_threads: set[str] = set()
    once = _Once()

    async def in_storage(fn, *args):
        outbox_threads.add("caller's")
        return await asyncio.to_thread(fn, *args)

    with BlockStore.open(tmp_path / "gw.db") as store:
        first = [store.add_heading_record(make_record(i)) for i in range(3)]

        async def main() -> dict:
            async with UplinkService(store, settings, "car-001", in_storage=in_storage) as up:
                send = up.publisher.send

                async def send_with_a_bug_once(records, payload):
                    if not once.fired:
                        once.fired = True
                        raise RuntimeError("a bug in the publisher")
                    return await send(records, payload)

                up.publisher.send = send_with_a_bug_once
                assert await until(lambda: once.fired, 20)
                assert await until(lambda: up.restarts.get("pump", 0) >= 1, 10)
                later = [store.add_heading_record(make_record(i)) for i in range(3, 6)]
                for rec in later:
                    up.offer(rec)
                ok = await until(lambda: store.outbox_count() == 0, 30)
                assert ok, str(up.status())
                assert await until(lambda: len(sub.records()) >= 6, 10)
                return up.status()

        status = asyncio.run(main())
    sub.close()
    received = {(r["vehicle"], r["seq"]) for _, r in sub.records()}
    assert {r.key for r in first} <= received and len(received) == 6
    assert status["restarts"] == {"pump": 1}
    assert status["tasks"]["uplink-pump"] is True
    assert outbox_threads == {"caller's"}
    assert not [t for t in threading.enumerate() if t.name.startswith("uplink")]
