"""MQTT publisher: paho-mqtt 2.x through the local SOCKS5 bridge (or directly).

QoS 1 on `<prefix>/<vehicle>/heading`; `send` returns only on the PUBACK of its publish, so a
record leaves the outbox only when the broker has it. A retained status message on
`<prefix>/<vehicle>/status` says online (published on each connect) and a last will with the
same topic, retained, says offline when the link dies without a goodbye. A clean stop (the
publisher's task cancelled: SIGTERM) publishes the offline status itself, retained, QoS 1, and
waits up to `goodbye_timeout_s` for its PUBACK before the DISCONNECT, because a clean
DISCONNECT discards the will: without the goodbye the broker would keep "online" forever.
When that PUBACK does not come in time, the connection ends so that the broker still
publishes the will (MQTT 5: DISCONNECT with reason "with will message"; 3.1.1: the socket is
closed without a DISCONNECT).

One paho client per connection: when a connection dies, the client is discarded with the
publishes it still held, and the pump sends those records again (a duplicate only when the
PUBACK was lost). paho's own reconnect would resend them as well, doubling every unacked
publish. MQTT v5 is tried first with protocol "auto"; a broker that closes the connection or
refuses the version gets 3.1.1 on the next attempt, and the version that worked is kept.

Batches go in `encoding` (uplink.wire.encode_payload: CBOR by default, JSON when a batch
cannot be). Over MQTT v5, when the broker's CONNACK grants topic aliases, the first publish of
a connection carries the heading topic with alias 1 and the others the alias alone (an empty
topic): ~25 bytes less per message. A new connection sets the alias again.

Downlink: each connection subscribes to the vehicle's command topics `<prefix>/<vehicle>/cmd/#`
(QoS 1); a command (retained by the fleet, so one sent while the car was offline arrives on
reconnection) goes to `commands` (uplink.commands.CommandDesk: validated, applied, counted)
and its acknowledgement to `<prefix>/<vehicle>/ack`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import ssl
import time
from collections.abc import Callable
from typing import Any

import paho.mqtt.client as mqtt
import socks
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.reasoncodes import ReasonCode

from gyrogate.backoff import Backoff
from gyrogate.log import get_logger
from gyrogate.records import HeadingRecord
from gyrogate.uplink.commands import CommandDesk
from gyrogate.uplink.settings import MqttSettings
from gyrogate.uplink.wire import PublishError, PublishRejected, UplinkError, encode_payload

log = get_logger(__name__)

GOODBYE_TIMEOUT_S = 2.0  # default wait for the PUBACK of the offline status on a clean stop


class MqttPublisher:
    """Publishes batches; run() keeps the connection (start it as a task).

    vehicle: the vehicle id (topics, client id).
    settings: broker, credentials, TLS, protocol, keep-alive.
    socks_port: the local SOCKS5 bridge on 127.0.0.1; None connects directly.
    ack_timeout_s: a publish without PUBACK this long counts as failed and drops the
        connection (s).
    connect_timeout_s: TCP (through the bridge) and MQTT connect, until CONNACK (s).
    reconnect_initial_s, reconnect_max_s: capped exponential retry delay with jitter (s).
    goodbye_timeout_s: on a clean stop, how long to wait for the PUBACK of the offline
        status (s); a stop takes at most about this much longer.
    encoding: "cbor" or "json" (uplink.encoding).
    """

    max_records = 1000

    def __init__(
        self,
        vehicle: str,
        settings: MqttSettings,
        *,
        socks_port: int | None = None,
        ack_timeout_s: float = 60.0,
        connect_timeout_s: float = 60.0,
        reconnect_initial_s: float = 1.0,
        reconnect_max_s: float = 60.0,
        goodbye_timeout_s: float = GOODBYE_TIMEOUT_S,
        encoding: str = "json",
    ) -> None:
        self.vehicle = vehicle
        self.encoding = encoding
        self.settings = settings
        self.socks_port = socks_port
        self.ack_timeout_s = ack_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.reconnect_initial_s = reconnect_initial_s
        self.reconnect_max_s = reconnect_max_s
        self.goodbye_timeout_s = goodbye_timeout_s
        prefix = settings.topic_prefix.rstrip("/")
        self.topic = f"{prefix}/{vehicle}/heading"
        self.status_topic = f"{prefix}/{vehicle}/status"
        self.command_topic = f"{prefix}/{vehicle}/cmd/#"  # the ACL's only readable topics
        self.ack_topic = f"{prefix}/{vehicle}/ack"
        self.event_topic = f"{prefix}/{vehicle}/event"  # driving events, QoS 1
        self.edr_topic = f"{prefix}/{vehicle}/edr"  # the recorder's windows, QoS 1
        self._command_tasks: set[asyncio.Task[None]] = set()
        self.commands = CommandDesk(vehicle)
        self._protocol = {"5": mqtt.MQTTv5, "3.1.1": mqtt.MQTTv311}.get(settings.protocol)
        self._protocol_found = self._protocol is not None
        self._client: mqtt.Client | None = None
        self._connected = asyncio.Event()
        self._dead: asyncio.Event = asyncio.Event()
        self._pending: dict[int, asyncio.Future[None]] = {}
        self._kick = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.connects = 0
        self.disconnects = 0
        self.publishes = 0
        self.acks = 0
        self.last_error: str | None = None
        self.protocol_in_use: str | None = None
        self.goodbye: str | None = None  # how the last clean stop ended (acked / will / ...)
        self._alias_max = 0  # topic aliases the broker grants on this connection (MQTT v5)
        self._alias_set = False  # alias 1 names the heading topic on this connection
        self.batches_by_encoding: dict[str, int] = {}
        self.payload_bytes = 0

    def ready(self) -> bool:
        return self._connected.is_set()

    def kick(self) -> None:
        """The link is back (modem online): retry now instead of at the end of the backoff."""
        self._kick.set()

    def status(self) -> dict[str, Any]:
        return {
            "connected": self.ready(),
            "protocol": self.protocol_in_use,
            "connects": self.connects,
            "disconnects": self.disconnects,
            "publishes": self.publishes,
            "acks": self.acks,
            "in_flight": len(self._pending),
            "last_error": self.last_error,
            "goodbye": self.goodbye,
            "encoding": self.encoding,
            "batches_by_encoding": dict(self.batches_by_encoding),
            "payload_bytes": self.payload_bytes,
            "topic_alias": self._alias_max > 0,
            "commands": self.commands.status(),
        }

    # --- the connection ------------------------------------------------------------------

    def _status_payload(self, online: bool) -> bytes:
        return json.dumps(
            {"v": 1, "vehicle": self.vehicle, "online": online, "t_unix_s": round(time.time(), 3)},
            separators=(",", ":"),
        ).encode()

    def _make_client(self, protocol: mqtt.MQTTProtocolVersion) -> mqtt.Client:
        s = self.settings
        client = mqtt.Client(
            CallbackAPIVersion.VERSION2,
            client_id=f"gyrogate-{self.vehicle}",
            protocol=protocol,
            clean_session=None if protocol == mqtt.MQTTv5 else True,
        )
        if self.socks_port is not None:
            client.proxy_set(
                proxy_type=socks.SOCKS5,
                proxy_addr="127.0.0.1",
                proxy_port=self.socks_port,
                proxy_rdns=True,
            )
        if s.username:
            client.username_pw_set(s.username, s.password or None)
        if s.tls:
            ctx = ssl.create_default_context(cafile=s.ca_file or None)
            client.tls_set_context(ctx)
        client.will_set(self.status_topic, self._status_payload(False), qos=1, retain=True)
        # DNS and TCP connect through the modem take several round trips (USOCO up to 20 s)
        client.connect_timeout = self.connect_timeout_s
        client.max_inflight_messages_set(0)  # the pump's window bounds what is in flight
        client.max_queued_messages_set(0)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_publish = self._on_publish
        client.on_connect_fail = self._on_connect_fail
        client.on_message = self._on_message
        return client

    async def run(self) -> None:
        """Connect, stay connected, reconnect with backoff; until cancelled."""
        self._loop = asyncio.get_running_loop()
        backoff = Backoff(self.reconnect_initial_s, self.reconnect_max_s)
        try:
            while True:
                protocol = self._protocol or mqtt.MQTTv5
                reached = await self._session(protocol)
                if reached:
                    backoff.reset()
                    if not self._protocol_found:
                        self._protocol, self._protocol_found = protocol, True
                elif not self._protocol_found:
                    # auto: the broker may not speak this version; try the other one next
                    self._protocol = mqtt.MQTTv311 if protocol == mqtt.MQTTv5 else mqtt.MQTTv5
                # a kick during the failed attempt (modem came online) skips the backoff
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(backoff.next_delay_s()):
                        await self._kick.wait()
                if self._kick.is_set():
                    backoff.reset()
        finally:
            await self._drop_client(goodbye=True)

    async def _session(self, protocol: mqtt.MQTTProtocolVersion) -> bool:
        """One connection; returns whether the broker accepted it (CONNACK success)."""
        s = self.settings
        self._dead = asyncio.Event()
        self._connected.clear()
        self._kick.clear()
        self._alias_max, self._alias_set = 0, False
        client = self._make_client(protocol)
        self._client = client
        reached = False
        stopping = False
        log.debug("mqtt.connecting", host=s.host, port=s.port)
        try:
            client.connect_async(s.host, s.port, keepalive=s.keepalive_s)
            client.loop_start()
            connect = asyncio.ensure_future(self._connected.wait())
            dead = asyncio.ensure_future(self._dead.wait())
            await asyncio.wait(
                {connect, dead}, timeout=self.connect_timeout_s, return_when="FIRST_COMPLETED"
            )
            connect.cancel()
            if self._connected.is_set():
                reached = True
                self.connects += 1
                self.protocol_in_use = "5" if protocol == mqtt.MQTTv5 else "3.1.1"
                log.info("mqtt.connected", host=s.host, port=s.port, protocol=self.protocol_in_use)
                client.publish(self.status_topic, self._status_payload(True), qos=1, retain=True)
                await dead
            else:
                dead.cancel()
                self.last_error = self.last_error or "connect timed out"
        except asyncio.CancelledError:
            stopping = True  # a clean stop: say goodbye while the connection is still up
            raise
        finally:
            await self._drop_client(goodbye=stopping)
        return reached

    async def _drop_client(self, goodbye: bool) -> None:
        client = self._client
        was_connected = self._connected.is_set() and not self._dead.is_set()
        self._connected.clear()  # no new sends from here on
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(PublishError(f"connection lost: {self.last_error}"))
        self._pending.clear()
        if client is None:
            return
        acked = False
        if goodbye and was_connected:
            try:
                acked = await self._say_offline(client)
            except asyncio.CancelledError:
                # the stop's own time ran out: leave so that the will says offline
                self._client = None
                self._end_with_will(client)
                raise
        self._client = None
        if goodbye and was_connected and not acked:
            self._end_with_will(client)
        else:
            with contextlib.suppress(OSError, ValueError, RuntimeError):
                client.disconnect()
        await asyncio.to_thread(client.loop_stop)

    async def _say_offline(self, client: mqtt.Client) -> bool:
        """Publish the retained offline status; True when the broker acknowledged it within
        goodbye_timeout_s. Runs while the task is being cancelled, so it shields its wait."""
        fut = asyncio.get_running_loop().create_future()
        info = client.publish(self.status_topic, self._status_payload(False), qos=1, retain=True)
        if info.rc != mqtt.MQTT_ERR_SUCCESS:
            self.goodbye = f"not sent: {mqtt.error_string(info.rc)}"
            return False
        self._pending[info.mid] = fut
        try:
            async with asyncio.timeout(self.goodbye_timeout_s):
                await asyncio.shield(fut)
        except TimeoutError:
            self.goodbye = f"no PUBACK within {self.goodbye_timeout_s:g} s"
            log.warning("mqtt.goodbye_unacknowledged", timeout_s=self.goodbye_timeout_s)
            return False
        except UplinkError as exc:
            self.goodbye = f"not acknowledged: {exc}"
            return False
        finally:
            self._pending.pop(info.mid, None)
        self.goodbye = "acknowledged"
        log.info("mqtt.offline_published", topic=self.status_topic)
        return True

    def _end_with_will(self, client: mqtt.Client) -> None:
        """End the connection so that the broker publishes the will (offline)."""
        if self.protocol_in_use == "5":
            with contextlib.suppress(OSError, ValueError, RuntimeError):
                client.disconnect(reasoncode=ReasonCode(PacketTypes.DISCONNECT, identifier=4))
            return
        # MQTT 3.1.1 has no such DISCONNECT: a connection lost without one fires the will.
        sock = client.socket()
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()

    # --- paho callbacks (paho's thread) -------------------------------------------------

    def _post(self, fn: Callable[..., None], *args: object) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(fn, *args)

    def _on_connect(
        self,
        client: mqtt.Client,
        userdata: object,
        flags: mqtt.ConnectFlags,
        reason_code: ReasonCode,
        properties: Properties | None,
    ) -> None:
        if reason_code.is_failure:
            self.last_error = f"broker refused: {reason_code}"
            self._post(self._dead.set)
        else:
            # Set before the loop learns of the connection, so every send sees it.
            self._alias_max = int(getattr(properties, "TopicAliasMaximum", 0) or 0)
            # Every connection: a retained command waiting for this car comes now.
            client.subscribe(self.command_topic, qos=1)
            self._post(self._connected.set)

    def _on_connect_fail(self, client: mqtt.Client, userdata: object) -> None:
        self.last_error = "connect failed"
        self._post(self._dead.set)

    def _on_disconnect(
        self,
        client: mqtt.Client,
        userdata: object,
        flags: mqtt.DisconnectFlags,
        reason_code: ReasonCode,
        properties: Properties | None,
    ) -> None:
        self.disconnects += 1
        self.last_error = f"disconnected: {reason_code}"
        self._post(self._dead.set)

    def _on_message(self, client: mqtt.Client, userdata: object, msg: mqtt.MQTTMessage) -> None:
        if msg.payload:  # empty: a retained command deleted, nothing to do
            self._post(self._command, client, msg.topic, bytes(msg.payload))

    def _command(self, client: mqtt.Client, topic: str, payload: bytes) -> None:
        # a command may need the storage thread (edr_ack): answered once it is applied
        task = asyncio.ensure_future(self._answer(client, topic, payload))
        self._command_tasks.add(task)
        task.add_done_callback(self._command_tasks.discard)

    async def _answer(self, client: mqtt.Client, topic: str, payload: bytes) -> None:
        ack = await self.commands.handle_async(topic, payload)
        if client is self._client:
            client.publish(self.ack_topic, json.dumps(ack, separators=(",", ":")), qos=1)

    def _on_publish(
        self,
        client: mqtt.Client,
        userdata: object,
        mid: int,
        reason_code: ReasonCode,
        properties: Properties,
    ) -> None:
        self._post(self._acked, mid, reason_code)

    def _acked(self, mid: int, reason_code: ReasonCode | None) -> None:
        fut = self._pending.pop(mid, None)
        if fut is None or fut.done():
            return
        self.acks += 1
        if reason_code is not None and getattr(reason_code, "is_failure", False):
            fut.set_exception(PublishRejected(f"broker refused the publish: {reason_code}"))
        else:
            fut.set_result(None)

    # --- publishing ---------------------------------------------------------------------

    def _publish(self, client: mqtt.Client, payload: bytes) -> mqtt.MQTTMessageInfo:
        if not self._alias_max:
            return client.publish(self.topic, payload, qos=1)
        props = Properties(PacketTypes.PUBLISH)
        props.TopicAlias = 1
        info = client.publish("" if self._alias_set else self.topic, payload, 1, False, props)
        if info.rc == mqtt.MQTT_ERR_SUCCESS:
            self._alias_set = True  # paho sends in order: the later ones follow this one
        return info

    async def send(self, records: list[HeadingRecord], payload: bytes) -> None:
        client = self._client
        if client is None or not self._connected.is_set():
            raise PublishError("not connected")
        payload, encoding = encode_payload(records, payload, self.encoding)
        info = self._publish(client, payload)
        if info.rc != mqtt.MQTT_ERR_SUCCESS:
            raise PublishError(f"publish failed: {mqtt.error_string(info.rc)}")
        self.batches_by_encoding[encoding] = self.batches_by_encoding.get(encoding, 0) + 1
        self.payload_bytes += len(payload)
        await self._wait_puback(info)

    async def send_events(self, payload: bytes) -> None:
        """A JSON array of event messages (storage.event_outbox) on the event topic, QoS 1;
        returns once the broker acknowledged it."""
        await self._send_on(self.event_topic, payload)

    async def send_edr(self, payload: bytes) -> None:
        """One message of the recorder's upload (gyrogate.edr_wire, CBOR) on the edr topic,
        QoS 1; returns once the broker acknowledged it."""
        await self._send_on(self.edr_topic, payload)

    async def _send_on(self, topic: str, payload: bytes) -> None:
        client = self._client
        if client is None or not self._connected.is_set():
            raise PublishError("not connected")
        info = client.publish(topic, payload, qos=1)
        if info.rc != mqtt.MQTT_ERR_SUCCESS:
            raise PublishError(f"publish failed: {mqtt.error_string(info.rc)}")
        self.payload_bytes += len(payload)
        await self._wait_puback(info)

    async def _wait_puback(self, info: mqtt.MQTTMessageInfo) -> None:
        fut = asyncio.get_running_loop().create_future()
        self._pending[info.mid] = fut
        self.publishes += 1
        try:
            await asyncio.wait_for(asyncio.shield(fut), self.ack_timeout_s)
        except TimeoutError:
            self._pending.pop(info.mid, None)
            self.last_error = f"no PUBACK within {self.ack_timeout_s:g} s"
            self._dead.set()  # the connection is not trustworthy any more
            raise PublishError(self.last_error) from None
        except asyncio.CancelledError:
            # the waiter is gone: a PUBACK or a lost connection after this has no one to tell
            # (an exception set on the future then would be reported as never retrieved)
            self._pending.pop(info.mid, None)
            raise
