"""MQTT ingest: one worker of the shared subscription `$share/<group>/<prefix>/+/heading`.

The broker hands each message to one member of the group, so N workers (on any number of
machines) split the load. A message is acknowledged (PUBACK) only after its records are
committed: paho runs with manual_ack, the network thread validates and queues, and a writer
thread commits whatever has queued up (group commit: one transaction for many messages under
load, one per message when idle), then acks those messages in the order they arrived.

Crash safety: the worker has a stable client id and a persistent MQTT v5 session, so the
broker keeps what was in flight to a killed worker and hands it back when it reconnects
(mosquitto); brokers that redispatch a dead member's messages to the rest of the group (EMQX)
need no restart. Either way a record may come twice: the database ignores duplicates.

With a commit log (bench instrumentation: `fleet worker --commit-log FILE`), the writer
appends a line per committed batch (its `ingested_at` stamp in microseconds and the time the
commit returned): the ingest bench's latency is measured to that, since the stamp is taken
before the transaction.

The same group takes the event data recorder's windows (`+/edr`, fleet.edr): each message
checked and stored once, and when a window's last chunk is stored the worker publishes its
`edr_ack` command to the car (after the commit, before the message's PUBACK: a worker killed
in between gets the message again and acknowledges again); the car's answers (`+/ack`) to
those are recorded and the retained command cleared.

Acks of messages received on an earlier connection are not sent: after a reconnect the broker
resends them (same packet id, DUP set) and those copies are acked once stored again.
"""

from __future__ import annotations

import json
import queue
import socket
import ssl
import struct
import threading
import time
from dataclasses import dataclass, field

import paho.mqtt.client as mqtt
from paho.mqtt import _packet
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from sqlalchemy.exc import SQLAlchemyError

from gyrogate.fleet.db import PARTITION_DAYS_AHEAD, FleetDB, stamp_us
from gyrogate.fleet.edr import (
    EDR_ACK_EXPIRY_S,
    EdrFleetStore,
    ack_command,
    ack_topic,
    edr_ack_answered,
    parse_edr,
)
from gyrogate.fleet.events import EventStore, parse_events
from gyrogate.fleet.rejects import RejectCounter
from gyrogate.fleet.schema import Limits, Reject, validate_status
from gyrogate.fleet.settings import FleetSettings
from gyrogate.fleet.wire_decode import EncodingLog, validate_payload
from gyrogate.log import get_logger

log = get_logger("gyrogate.fleet.mqtt")
RETRY_MIN_S = 0.2
RETRY_MAX_S = 10.0
# PostgreSQL: how often the writer makes sure the next days' partitions exist.
PARTITIONS_CHECK_S = 3600.0


def parse_hostport(text: str, default_port: int) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        return text, default_port
    return host.strip("[]"), int(port)


def default_client_id(settings: FleetSettings) -> str:
    return settings.client_id or f"{settings.group}-{socket.gethostname()}"


_PROPERTY_TABLES: dict[int, dict] = {}  # packet type -> the tables of its Properties


class _InboundProperties(Properties):
    """paho's Properties of a received packet, with its lookup tables built once per packet
    type instead of once per message (paho builds two dicts of 27 entries, 27 list lookups
    and, to clear, 27 string replacements for every PUBLISH: a fifth of a worker's CPU).
    The tables are only read; properties a packet carries are set and checked by paho's own
    code as before."""

    _TABLES = ("packetType", "types", "names", "properties")

    def __init__(self, packetType):
        template = _PROPERTY_TABLES.get(packetType)
        if template is None:
            template = {k: Properties(packetType).__dict__[k] for k in self._TABLES}
            _PROPERTY_TABLES[packetType] = template
        self.__dict__.update(template)

    def clear(self):
        for key in [k for k in self.__dict__ if k not in self._TABLES]:
            del self.__dict__[key]


def _fast_inbound_properties() -> None:
    """Decode received packets with _InboundProperties (paho's decoder looks the class up
    in its module at every packet)."""
    _packet.Properties = _InboundProperties


def _buffered_reads(client: mqtt.Client, chunk_bytes: int = 65536) -> None:
    """Make paho read what the socket holds in one recv and parse every packet in it per
    wakeup. paho 2 reads a packet with a recv per header byte, then the rest, and returns to
    select() after each packet: five system calls a message, most of a worker's network
    thread at thousands of messages a second. Its packet parser and all state stay paho's;
    only `_sock_recv` (where it reads) and `loop_read` (how many packets a wakeup parses)
    change. Data left from an earlier socket is dropped on a reconnect."""
    state = {"sock": None, "data": b"", "pos": 0}
    sock_recv = client._sock_recv
    loop_read = client.loop_read

    def buffered_recv(bufsize: int) -> bytes:
        if state["sock"] is not client._sock:
            state.update(sock=client._sock, data=b"", pos=0)
        data, pos = state["data"], state["pos"]
        if pos >= len(data):
            data, pos = sock_recv(chunk_bytes), 0  # BlockingIOError when nothing is there
            state["data"] = data
            if not data:
                state["pos"] = 0
                return data  # the connection closed
        end = min(pos + bufsize, len(data))
        state["pos"] = end
        return data[pos:end]

    def drain_read(max_packets: int = 1) -> mqtt.MQTTErrorCode:
        rc = loop_read(max_packets)
        # Every whole packet already read is parsed before select() sleeps again: the
        # socket would not wake it for data that is in the buffer.
        while (
            rc == mqtt.MQTTErrorCode.MQTT_ERR_SUCCESS
            and client._sock is not None
            and state["sock"] is client._sock
            and state["pos"] < len(state["data"])
        ):
            rc = loop_read(max_packets)
        return rc

    client._sock_recv = buffered_recv  # type: ignore[method-assign]
    client.loop_read = drain_read  # type: ignore[method-assign]


def _ack_qos1(client: mqtt.Client, mids: list[int]) -> None:
    """PUBACKs of QoS 1 messages, as `client.ack` sends them (no reason code: success),
    queued as one write: paho's `ack` wakes its network thread and makes a send() for each,
    a quarter of a worker's CPU at a few hundred messages a commit."""
    if mids:
        packet = b"".join([_PUBACK.pack(mqtt.PUBACK, 2, mid) for mid in mids])
        client._packet_queue(mqtt.PUBACK, packet, 0, 1)


_PUBACK = struct.Struct("!BBH")


_KINDS = ("heading", "status", "event", "edr", "ack")


def publish_edr_ack(client: mqtt.Client, prefix: str, vehicle: str, edr_id: int) -> bool:
    """Publish the edr_ack command of a window whose every chunk is stored (retained, QoS 1,
    expiring after EDR_ACK_EXPIRY_S); False when paho could not take it."""
    props = Properties(PacketTypes.PUBLISH)
    props.MessageExpiryInterval = EDR_ACK_EXPIRY_S
    cmd = json.dumps(ack_command(vehicle, edr_id), separators=(",", ":"))
    info = client.publish(
        ack_topic(prefix, vehicle, edr_id), cmd, qos=1, retain=True, properties=props
    )
    if info.rc != mqtt.MQTT_ERR_SUCCESS:
        # the car's next message of the window (it resends what was not acknowledged
        # after a reconnect) brings another try
        log.warning(
            "edr ack not published",
            vehicle=vehicle,
            edr_id=edr_id,
            error=mqtt.error_string(info.rc),
        )
        return False
    log.info("edr window complete; acknowledged to the car", vehicle=vehicle, edr_id=edr_id)
    return True


@dataclass
class _Message:
    mid: int
    qos: int
    generation: int
    vehicle: str
    rows: list
    rejects: list[Reject]
    statuses: list = field(default_factory=list)  # (vehicle, online, t_unix_s)
    events: list = field(default_factory=list)  # driving events' rows (fleet.events)
    edr: list = field(default_factory=list)  # checked recorder messages (fleet.edr)
    edr_acks: list = field(default_factory=list)  # (vehicle, edr_id) the car acknowledged


class VehicleRegistry:
    """Which vehicle ids are registered, cached for the writer thread.

    A registered id is remembered for good; an unknown one is looked up again at most every
    `recheck_s`, so a flood of messages for made-up ids costs one query per id and interval.
    """

    def __init__(self, db: FleetDB, recheck_s: float = 2.0, max_unknown: int = 100_000):
        self.db = db
        self.recheck_s = recheck_s
        self.max_unknown = max_unknown
        self._known: set[str] = set()
        self._unknown_until: dict[str, float] = {}

    def preload(self, max_ids: int = 1_000_000) -> None:
        """Learn the registered ids in one query, so a worker starting under full load does
        not look up each vehicle of its first minute's messages batch by batch."""
        ids = self.db.registered_ids(max_ids)
        if ids is not None:
            self._known |= ids

    def unknown(self, ids: set[str]) -> set[str]:
        now = time.monotonic()
        ask = {v for v in ids - self._known if self._unknown_until.get(v, 0.0) <= now}
        if ask:
            found = self.db.registered(ask)
            self._known |= found
            if len(self._unknown_until) + len(ask) > self.max_unknown:
                self._unknown_until.clear()
            for v in ask - found:
                self._unknown_until[v] = now + self.recheck_s
        return ids - self._known

    def learn(self, ids: set[str]) -> None:
        self._known |= ids
        for v in ids:
            self._unknown_until.pop(v, None)


@dataclass
class IngestStats:
    messages: int = 0
    records: int = 0  # stored for the first time
    duplicates: int = 0
    rejected: int = 0
    batches: int = 0
    db_errors: int = 0
    connects: int = 0
    extra: dict = field(default_factory=dict)


class MqttIngestWorker:
    """One ingest worker: a paho client thread and a writer thread. start() / stop().

    client_id: stable id of this worker (its session lives on the broker under it).
    commit_log: a file to append one line per committed batch to (its `ingested_at` stamp in
    microseconds and the Unix time the commit returned): the ingest bench's instrumentation.
    """

    def __init__(
        self,
        db: FleetDB,
        settings: FleetSettings,
        client_id: str,
        rejects: RejectCounter | None = None,
        *,
        drain: bool = False,
        commit_log: str | None = None,
    ):
        self.db = db
        self.commit_log_path = commit_log
        self.drain_only = drain
        self.settings = settings
        self.client_id = client_id
        self.rejects = rejects or RejectCounter(settings.reject_log_interval_s)
        self.limits = Limits(
            settings.max_payload_bytes, settings.max_records, settings.max_future_s
        )
        self.stats = IngestStats()
        self.subscribed = threading.Event()
        self.failed = threading.Event()
        self._queue: queue.Queue[_Message] = queue.Queue()
        self._stop = threading.Event()
        self._generation = 0
        self._prefix = settings.topic_prefix.rstrip("/") + "/"
        self._vehicles = VehicleRegistry(db)
        self.encodings = EncodingLog(db)  # JSON or CBOR, per vehicle (fleet.wire_decode)
        self.event_store = EventStore(db.engine)
        self.events_stored = 0
        self.edr_store = EdrFleetStore(db.engine)
        self.edr_acks_sent = 0
        self.edr_acks_answered = 0
        # Drain mode: messages received and not yet acked, when the last one came, and
        # whether the session's subscriptions are gone (or there was no session at all).
        self._unacked = 0
        self._unacked_lock = threading.Lock()
        self._last_message_at = time.monotonic()
        self._drain_unsubscribed = threading.Event()
        self._writer = threading.Thread(target=self._write_loop, name="fleet-writer", daemon=True)
        self._commit_log = None
        self.client = self._make_client()

    @property
    def topic_filter(self) -> str:
        return f"$share/{self.settings.group}/{self._prefix}+/heading"

    @property
    def event_filter(self) -> str:
        return f"$share/{self.settings.group}/{self._prefix}+/event"

    @property
    def edr_filter(self) -> str:
        return f"$share/{self.settings.group}/{self._prefix}+/edr"

    @property
    def ack_filter(self) -> str:
        # the cars' answers to commands: those to edr_ack are this worker's business
        return f"$share/{self.settings.group}/{self._prefix}+/ack"

    def _filters(self) -> list[str]:
        return [
            self.topic_filter,
            self.status_filter,
            self.event_filter,
            self.edr_filter,
            self.ack_filter,
        ]

    @property
    def status_filter(self) -> str:
        # Not shared: retained messages reach only plain subscriptions. Every worker gets
        # every status (a few per vehicle and connection); the upsert is idempotent.
        return f"{self._prefix}+/status"

    def _make_client(self) -> mqtt.Client:
        s = self.settings
        client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=self.client_id,
            protocol=mqtt.MQTTv5,
            manual_ack=True,
        )
        _buffered_reads(client)
        _fast_inbound_properties()
        if s.mqtt_username:
            client.username_pw_set(s.mqtt_username, s.mqtt_password or None)
        if s.mqtt_ca_file:
            client.tls_set(ca_certs=s.mqtt_ca_file, tls_version=ssl.PROTOCOL_TLS_CLIENT)
        client.reconnect_delay_set(0.5, 10)
        client.on_connect = self._on_connect
        client.on_connect_fail = self._on_connect_fail
        client.on_disconnect = self._on_disconnect
        client.on_subscribe = self._on_subscribe
        client.on_unsubscribe = self._on_unsubscribe
        client.on_message = self._on_message
        return client

    # --- paho thread -----------------------------------------------------------------------

    def _on_connect(self, client, _userdata, flags, reason_code, _properties) -> None:
        if reason_code.is_failure:
            log.error("broker refused the connection", reason=str(reason_code))
            return
        self.stats.connects += 1
        log.info(
            "connected",
            client_id=self.client_id,
            session_present=flags.session_present,
            filter=self.topic_filter,
        )
        if not self.drain_only:
            client.subscribe([(f, 1) for f in self._filters()])
        elif flags.session_present:
            # Leave the group first so the broker queues nothing new here; what it queued
            # already stays in the session and keeps coming until it is all acked.
            client.unsubscribe(self._filters())
        else:
            self._drain_unsubscribed.set()  # no session on the broker: nothing to drain

    def _on_connect_fail(self, _client, _userdata) -> None:
        log.warning("broker unreachable; retrying", broker=self.settings.mqtt)

    def _on_subscribe(self, _client, _userdata, _mid, reason_codes, _properties) -> None:
        if all(not rc.is_failure for rc in reason_codes):
            self.subscribed.set()
            log.info("subscribed", client_id=self.client_id)
        else:
            log.error("subscription refused", reasons=[str(rc) for rc in reason_codes])

    def _on_unsubscribe(self, _client, _userdata, _mid, _reason_codes, _properties) -> None:
        self._drain_unsubscribed.set()

    def _on_disconnect(self, _client, _userdata, _flags, reason_code, _properties) -> None:
        self._generation += 1
        self.subscribed.clear()
        if not self._stop.is_set():
            log.warning("disconnected from the broker", reason=str(reason_code))

    def _on_message(self, _client, _userdata, msg: mqtt.MQTTMessage) -> None:
        with self._unacked_lock:
            self._unacked += 1
            self._last_message_at = time.monotonic()
        try:
            topic = msg.topic
            vehicle = "?"
            kind = topic.rpartition("/")[2]
            if topic.startswith(self._prefix) and kind in _KINDS:
                vehicle = topic[len(self._prefix) : -len(kind) - 1] or "?"
            if kind == "edr":
                item = _Message(msg.mid, msg.qos, self._generation, vehicle, [], [])
                item.edr, item.rejects = parse_edr(msg.payload, vehicle)
            elif kind == "ack":
                item = _Message(msg.mid, msg.qos, self._generation, vehicle, [], [])
                item.edr_acks = edr_ack_answered(msg.payload, vehicle)
            elif kind == "event":
                item = _Message(msg.mid, msg.qos, self._generation, vehicle, [], [])
                item.events, item.rejects = parse_events(msg.payload, vehicle)
            elif kind == "status":
                item = _Message(msg.mid, msg.qos, self._generation, vehicle, [], [])
                # An empty payload deletes a retained message (MQTT's way): nothing to store,
                # nothing wrong. Acked like any other.
                status = (
                    validate_status(msg.payload, vehicle, limits=self.limits)
                    if msg.payload
                    else None
                )
                if isinstance(status, Reject):
                    item.rejects.append(status)
                elif status is not None:
                    item.statuses.append((vehicle, *status))
            else:
                encoding, result = validate_payload(msg.payload, vehicle, self.limits)
                if result.rows:
                    self.encodings.seen(vehicle, encoding)
                item = _Message(
                    msg.mid, msg.qos, self._generation, vehicle, result.rows, result.rejects
                )
        except Exception as exc:  # never let input take the network thread down
            item = _Message(
                msg.mid, msg.qos, self._generation, "?", [], [Reject("bad_envelope", repr(exc))]
            )
        self._queue.put(item)

    # --- writer thread ---------------------------------------------------------------------

    def _take_batch(self) -> list[_Message]:
        try:
            first = self._queue.get(timeout=0.2)
        except queue.Empty:
            return []
        batch = [first]
        rows = len(first.rows)
        # The wait after the first item is what keeps the batches large at full load (a
        # rule that skipped it when the last transaction had run that long cut the median
        # at 10,000 records/s from 30 to 17 ms but raised the p99 at 20,000: fleet/README.md).
        deadline = time.monotonic() + self.settings.batch_max_wait_s
        while rows < self.settings.batch_max_records:
            timeout = deadline - time.monotonic()
            try:
                item = (
                    self._queue.get_nowait() if timeout <= 0 else self._queue.get(timeout=timeout)
                )
            except queue.Empty:
                break
            batch.append(item)
            rows += len(item.rows)
        return batch

    def _commit(self, batch: list[_Message]) -> None:
        """Store a batch, retrying only transient database errors; then ack every message.

        What the database refuses for good (FleetDB.store isolates it down to the single row
        or status) is counted as `unstorable` and acked with the rest: retrying it could only
        hold back every message behind it, here and in the session after a restart.
        """
        delay_s = RETRY_MIN_S
        while True:
            try:
                self._screen_vehicles(batch)
                rows = [r for m in batch for r in m.rows]
                statuses = [st for m in batch for st in m.statuses]
                stamp_s = time.time()
                result = self.db.store(rows, statuses, now_s=stamp_s)
                self.events_stored += self.event_store.store([e for m in batch for e in m.events])
                complete = self.edr_store.store([e for m in batch for e in m.edr])
                answered = [a for m in batch for a in m.edr_acks]
                for vehicle, edr_id in answered:
                    self.edr_store.car_acked(vehicle, edr_id)
                committed_s = time.time()
                break
            except (SQLAlchemyError, OSError) as exc:  # store() raised what a retry may cure
                # Not acknowledged, so nothing is lost: retry until the database is back.
                self.stats.db_errors += 1
                log.error(
                    "database write failed; retrying",
                    error=repr(exc)[:300],
                    records=sum(len(m.rows) for m in batch),
                    retry_in_s=delay_s,
                )
                if self._stop.wait(delay_s):
                    return  # stopping: unacknowledged, so the broker delivers them again
                delay_s = min(delay_s * 2, RETRY_MAX_S)
        for vehicle, edr_id in complete:
            self._send_edr_ack(vehicle, edr_id)
        for vehicle, edr_id in answered:
            # answered: a reconnection of the car must not bring it again
            self.client.publish(ack_topic(self._prefix, vehicle, edr_id), b"", qos=1, retain=True)
            self.edr_acks_answered += 1
        if self._commit_log is not None and rows:
            self._commit_log.write(f"{stamp_us(stamp_s)} {committed_s:.6f}\n")
        self.stats.batches += 1
        self.stats.messages += len(batch)
        self.stats.records += result.inserted
        self.stats.duplicates += result.duplicates
        for row, why in result.unstorable_rows:
            self._count([Reject("unstorable", why)], row["vehicle"])
        for st, why in result.unstorable_statuses:
            self._count([Reject("unstorable", "status: " + why)], st[0])
        generation = self._generation
        pubacks = []
        for m in batch:
            if m.rejects:
                self._count(m.rejects, m.vehicle)
            if m.qos == 1 and m.generation == generation:
                pubacks.append(m.mid)
            elif m.qos > 1 and m.generation == generation:
                self.client.ack(m.mid, m.qos)
        self._send_pubacks(pubacks)
        with self._unacked_lock:
            self._unacked -= len(batch)
        # after the acks: informational, and one statement for the vehicles first heard (or
        # heard in another encoding) in this batch
        self.encodings.flush()

    def _send_edr_ack(self, vehicle: str, edr_id: int) -> None:
        """Every chunk of the window is stored: the car may free it (uplink/commands.py)."""
        if publish_edr_ack(self.client, self._prefix, vehicle, edr_id):
            self.edr_acks_sent += 1
            self.edr_store.ack_sent(vehicle, edr_id)

    def _send_pubacks(self, mids: list[int]) -> None:
        _ack_qos1(self.client, mids)

    def _count(self, rejects: list[Reject], vehicle: str) -> None:
        self.stats.rejected += len(rejects)
        self.rejects.add(rejects, vehicle, "mqtt")

    def _screen_vehicles(self, batch: list[_Message]) -> None:
        """Turn the rows and statuses of unregistered vehicles into unknown_vehicle rejects
        (or register them, with auto_register). Raises on a database error (retried)."""
        wanted = {m.vehicle for m in batch if m.rows or m.statuses or m.events or m.edr}
        unknown = self._vehicles.unknown(wanted)
        if unknown and self.settings.auto_register:
            self.db.register_vehicles(unknown)
            log.info("vehicles registered on first message", vehicles=sorted(unknown)[:20])
            self._vehicles.learn(unknown)
            unknown = set()
        for m in batch:
            if m.vehicle in unknown and (m.rows or m.statuses or m.events or m.edr):
                kinds = ("events", m.events), ("an edr message", m.edr)
                what = next((k for k, v in kinds if v), "a status")
                if m.rows:
                    what = f"{len(m.rows)} records"
                m.rejects.append(Reject("unknown_vehicle", f"{what} of unregistered {m.vehicle}"))
                m.rows, m.statuses, m.events, m.edr = [], [], [], []

    def _flush_rejects(self) -> None:
        self.rejects.flush_to(self.db)

    def _write_loop(self) -> None:
        try:
            with self.db.pinned_ingest():
                self._write_loop_inner()
        except Exception as exc:
            # A bug, not input (input never raises): stop acking and let the process be
            # restarted; the broker still holds every unacknowledged message.
            log.exception("writer thread failed", error=repr(exc))
            self.failed.set()

    def _write_loop_inner(self) -> None:
        try:
            self._vehicles.preload()
        except SQLAlchemyError as exc:  # the batches look vehicles up as they come instead
            log.warning("could not preload the registered vehicles", error=repr(exc)[:300])
        last_flush = time.monotonic()
        last_ahead = last_flush  # FleetDB.open made the next days' partitions
        while True:
            stopping = self._stop.is_set()
            batch = self._take_batch()
            if batch:
                self._commit(batch)
            # One last pass after stop() so what was received is committed and acked; what
            # arrives later stays unacknowledged and comes back to the session.
            if stopping:
                break
            if time.monotonic() - last_flush >= self.settings.reject_flush_s:
                self._flush_rejects()
                last_flush = time.monotonic()
            if time.monotonic() - last_ahead >= PARTITIONS_CHECK_S:
                last_ahead = time.monotonic()
                try:
                    self.db.create_partitions_ahead(PARTITION_DAYS_AHEAD)
                except SQLAlchemyError as exc:  # a batch of a new day creates its own
                    log.warning("could not create partitions ahead", error=repr(exc)[:300])
        self._flush_rejects()

    # --- lifecycle -------------------------------------------------------------------------

    def start(self) -> None:
        host, port = parse_hostport(self.settings.mqtt, 1883)
        props = Properties(PacketTypes.CONNECT)
        props.SessionExpiryInterval = self.settings.session_expiry_s
        props.ReceiveMaximum = min(self.settings.receive_maximum, 65535)
        if self.commit_log_path:
            # Line-buffered: a worker killed mid-run loses at most the line being written.
            self._commit_log = open(self.commit_log_path, "a", buffering=1, encoding="utf-8")  # noqa: SIM115
        self._writer.start()
        self.client.connect_async(
            host,
            port,
            keepalive=self.settings.keepalive_s,
            clean_start=self.settings.session_expiry_s == 0,
            properties=props,
        )
        self.client.loop_start()

    def stop(self, timeout_s: float = 10.0, *, end_session: bool = False) -> None:
        """Stop taking messages, commit and ack what was received, then disconnect.

        end_session: disconnect with session expiry 0, so the broker discards the session
        (only once it holds nothing more: see drain).
        """
        self._stop.set()
        self._writer.join(timeout_s)
        props = None
        if end_session:
            props = Properties(PacketTypes.DISCONNECT)
            props.SessionExpiryInterval = 0
        self.client.disconnect(properties=props)
        self.client.loop_stop()
        if self._commit_log is not None and not self._writer.is_alive():
            self._commit_log.close()

    def drain(self, idle_s: float, stop: threading.Event) -> bool:
        """Empty and close this client id's persistent session (one no worker uses now).

        Connects to the session, unsubscribes it from the group, stores and acks what the
        broker had queued for it, and once nothing has come for `idle_s` after that (and
        everything received is acked) disconnects with session expiry 0. Returns True when
        the session is gone; False when `stop` came first (the session is kept, so a later
        drain finds what is left).
        """
        if not self.drain_only:
            raise RuntimeError("drain() needs MqttIngestWorker(..., drain=True)")
        self.start()
        while not stop.wait(min(0.2, idle_s)):
            with self._unacked_lock:
                quiet_s = time.monotonic() - self._last_message_at
                idle = self._unacked == 0 and self._queue.empty()
            if self._drain_unsubscribed.is_set() and idle and quiet_s >= idle_s:
                self.stop(end_session=True)
                log.info("session drained and closed", client_id=self.client_id,
                         messages=self.stats.messages, records=self.stats.records)  # fmt: skip
                return True
        self.stop()
        return False
