"""The MQTT broker fixture: `mqtt_broker` gives a running Broker(host, port, kind).

    from tests._broker import mqtt_broker  # noqa: F401  (then use it as a fixture)

mosquitto when /usr/sbin/mosquitto exists (MQTT 5 and 3.1.1), amqtt otherwise (3.1.1 only;
`broker.mqtt5` tells). `run_broker()` is the same outside pytest.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from gyrogate.bench.mqtt_broker import Broker, free_port, run_broker

__all__ = ["Broker", "free_port", "mqtt_broker", "run_broker"]


@pytest.fixture(scope="module")
def mqtt_broker() -> Iterator[Broker]:
    with run_broker() as broker:
        yield broker
