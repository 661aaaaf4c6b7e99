"""Commands to one vehicle (the downlink): live tracking, asked by an operator, delivered over
MQTT or in the HTTP ingest's answers.

`record_command` (fleet/command_store.py) writes the command to the table
`vehicle_commands`, the one store both deliveries read.
`CommandSender.live_tracking(vehicle, minutes, operator)` records it and publishes it,
retained, QoS 1, with an MQTT v5 message expiry of its own end, on
`<prefix>/<vehicle>/cmd/live-tracking` (uplink/commands.py on the car documents the payload
and validates it): a car offline now gets it when it reconnects, and a broker drops it once it
has no use. A car on HTTP gets the same JSON object in the `commands` list of its next ingest
answer (fleet/http_ingest.py, `pending_commands`: unacknowledged and not expired). The
acknowledgement comes back on `<prefix>/+/ack` or `POST /api/v1/command-acks`; both go
through `record_ack` (checked, written to the command's row), after which neither path
delivers that command again (the MQTT sender also clears the retained copy).
`commands_of(db, vehicle)` lists a vehicle's commands with their acknowledgements.
"""

from __future__ import annotations

import hmac
import json
import math
import threading
import time
import uuid
from typing import Any

import paho.mqtt.client as mqtt
from fastapi import Depends, HTTPException, Request
from fastapi.responses import JSONResponse
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from starlette.concurrency import run_in_threadpool

from gyrogate.fleet.command_store import (
    AckInvalid,
    ensure_commands_table,
    minutes_problem,
    record_ack,
    record_command,
    vehicle_commands,
)
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.edr import ack_topic
from gyrogate.fleet.mqtt_ingest import parse_hostport, publish_edr_ack
from gyrogate.fleet.settings import FleetSettings
from gyrogate.fleet.web_auth import same_origin
from gyrogate.log import get_logger
from gyrogate.vehicle_id import vehicle_id_problem

log = get_logger("gyrogate.fleet.commands")

COMMAND_TOPIC_KIND = "live-tracking"


class CommandSender:
    """One MQTT v5 client of the fleet server for commands and their acknowledgements."""

    def __init__(self, db: FleetDB, settings: FleetSettings, clock=time.time) -> None:
        self.db = db
        self.settings = settings
        self.clock = clock
        self.prefix = settings.topic_prefix.rstrip("/")
        ensure_commands_table(db)
        self.connected = threading.Event()
        self._latest: dict[str, str] = {}  # vehicle -> id of the command it has retained
        self.acks = 0
        self.bad_acks = 0
        self.client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=f"{settings.group}-commands-{uuid.uuid4().hex[:8]}",
            protocol=mqtt.MQTTv5,
        )
        if settings.mqtt_username:
            self.client.username_pw_set(settings.mqtt_username, settings.mqtt_password or None)
        if settings.mqtt_ca_file:
            self.client.tls_set(ca_certs=settings.mqtt_ca_file)
        self.client.on_connect = self._on_connect
        self.client.on_message = self._on_message

    def start(self) -> None:
        host, port = parse_hostport(self.settings.mqtt, 1883)
        self.client.connect_async(host, port)
        self.client.loop_start()

    def stop(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()

    def _on_connect(self, client, _userdata, _flags, reason_code, _properties) -> None:
        if reason_code.is_failure:
            log.error("commands: broker refused the connection", reason=str(reason_code))
            return
        client.subscribe(f"{self.prefix}/+/ack", qos=1)
        self.connected.set()

    def live_tracking(self, vehicle: str, minutes: float, operator: str) -> dict[str, Any]:
        """Record and publish the command; returns it. ValueError: a bad vehicle or minutes;
        ConnectionError: the broker is not reachable now (nothing recorded)."""
        problem = vehicle_id_problem(vehicle) or minutes_problem(minutes)
        if problem:
            raise ValueError(problem)
        if not self.connected.is_set():
            raise ConnectionError("the broker is not connected")
        now = self.clock()
        cmd = record_command(self.db, vehicle, minutes, operator, now)
        until = cmd["until_unix_s"]
        props = Properties(PacketTypes.PUBLISH)
        props.MessageExpiryInterval = max(1, math.ceil(until - now))
        info = self.client.publish(
            self._topic(vehicle), json.dumps(cmd), qos=1, retain=True, properties=props
        )
        if info.rc != mqtt.MQTT_ERR_SUCCESS:
            raise ConnectionError(f"publish failed: {mqtt.error_string(info.rc)}")
        self._latest[vehicle] = cmd["id"]
        log.info("command sent", vehicle=vehicle, id=cmd["id"], operator=operator, minutes=minutes)
        return cmd

    def edr_ack(self, vehicle: str, edr_id: int) -> None:
        """Publish the edr_ack of a window stored whole over HTTP, as the MQTT worker does
        for one stored from the broker (a car that is on MQTT again gets it there). Not
        connected yet: the HTTP answers carry it all the same (the command store)."""
        if self.connected.is_set():
            publish_edr_ack(self.client, self.prefix, vehicle, edr_id)

    def clear_edr_ack(self, vehicle: str, edr_id: int) -> None:
        """The car answered the window's edr_ack over HTTP: the retained one published for
        it goes, as the MQTT worker's goes when the answer comes from the broker (a car back
        on MQTT would otherwise get it again until it expires). Not connected: it stays
        until it expires, and a car that gets it answers again, which changes nothing."""
        if self.connected.is_set():
            self.client.publish(ack_topic(self.prefix, vehicle, edr_id), b"", qos=1, retain=True)

    def _topic(self, vehicle: str) -> str:
        return f"{self.prefix}/{vehicle}/cmd/{COMMAND_TOPIC_KIND}"

    def _on_message(self, client, _userdata, msg) -> None:
        vehicle = msg.topic[len(self.prefix) + 1 :].rpartition("/")[0]
        try:
            acked_id = record_ack(self.db, vehicle, msg.payload, self.clock())
        except AckInvalid:
            self.bad_acks += 1
            if self.bad_acks == 1:
                log.warning("commands: an acknowledgement that is not one", topic=msg.topic)
            return
        except SQLAlchemyError as exc:
            # paho's thread must live on; the car acknowledges again on its next connection
            # (the retained command is still there).
            log.error("commands: acknowledgement not recorded", error=str(exc)[:200])
            return
        if acked_id is None:
            return
        self.acks += 1
        if self._latest.get(vehicle) == acked_id:
            # Answered: a reconnection must not bring it again (a newer one stays).
            client.publish(self._topic(vehicle), b"", qos=1, retain=True)


def commands_of(db: FleetDB, vehicle: str, limit: int = 20) -> list[dict[str, Any]]:
    """The vehicle's latest commands, newest first, with their acknowledgements."""
    ensure_commands_table(db)
    q = (
        select(vehicle_commands)
        .where(vehicle_commands.c.vehicle == vehicle)
        .order_by(vehicle_commands.c.issued_at.desc())
        .limit(limit)
    )
    with db.engine.connect() as conn:
        rows = [r._mapping for r in conn.execute(q)]
    return [
        {
            "id": r["id"],
            "kind": r["kind"],
            "until_unix_s": r["until_unix_s"],
            "operator": r["operator"],
            "acknowledged": r["acked_at"] is not None,
            "accepted": r["accepted"],
            "reason": r["reason"],
        }
        for r in rows
    ]


CONNECT_WAIT_S = 5.0  # the broker's first connection, at most, before a publication


class LazySender:
    """The CommandSender, started on first use (an app without live tracking or EDR over
    HTTP never connects to the broker for it); the retained edr_ack of a window handled
    over HTTP (fleet.http_ingest's EdrAckTopic). Used from the event loop and from request
    worker threads."""

    def __init__(self, db: FleetDB, settings: FleetSettings) -> None:
        self._db, self._settings = db, settings
        self._sender: CommandSender | None = None
        self._lock = threading.Lock()

    def get(self) -> CommandSender:
        return self._started()[0]

    def _started(self) -> tuple[CommandSender, bool]:
        """The sender, and whether this call started it."""
        with self._lock:
            if self._sender is not None:
                return self._sender, False
            self._sender = CommandSender(self._db, self._settings)
            self._sender.start()
            return self._sender, True

    def _connected(self) -> CommandSender:
        # The call that starts the sender waits for its first connection (a worker thread,
        # at most CONNECT_WAIT_S), or the first window's edr_ack would never reach the
        # broker; later calls do not wait: while the broker is down they would hold a
        # request's thread each (the HTTP answers carry the command all the same).
        sender, started = self._started()
        if started:
            sender.connected.wait(CONNECT_WAIT_S)
        return sender

    def edr_ack(self, vehicle: str, edr_id: int) -> None:
        self._connected().edr_ack(vehicle, edr_id)

    def clear_edr_ack(self, vehicle: str, edr_id: int) -> None:
        self._connected().clear_edr_ack(vehicle, edr_id)


def add_command_routes(
    app, db: FleetDB, settings: FleetSettings, admin_operator
) -> LazySender | None:
    """POST /api/v1/vehicles/{vehicle}/live-tracking {"minutes": N} (admin operators; a
    browser session also needs same-origin and its CSRF token in X-CSRF-Token, like every
    state-changing request of this server) and GET .../commands (the acknowledgements).
    Returns, with a broker configured, what publishes the edr_ack of a window stored over
    HTTP and clears it once answered over HTTP (fleet.http_ingest's edr_acks), else None."""
    lazy = LazySender(db, settings)
    sender = lazy.get
    admin = Depends(admin_operator)

    @app.post(
        "/api/v1/vehicles/{vehicle}/live-tracking",
        summary="Ask one vehicle for live tracking (every record, 1 a second) for N minutes",
    )
    async def post_live_tracking(vehicle: str, request: Request, operator=admin):
        if operator.csrf:  # a browser session, not a bearer token
            token = request.headers.get("x-csrf-token", "")
            if not same_origin(request) or not hmac.compare_digest(token, operator.csrf):
                raise HTTPException(403, "cross-origin request or CSRF token missing or wrong")
        try:
            body = json.loads(await request.body())
        except (ValueError, UnicodeDecodeError):
            raise HTTPException(422, 'body: JSON {"minutes": N}') from None
        minutes = body.get("minutes") if isinstance(body, dict) else None
        problem = vehicle_id_problem(vehicle) or minutes_problem(minutes)
        if problem:
            raise HTTPException(422, problem)
        if not settings.mqtt:
            # No broker: stored only, the car gets it in its next HTTP ingest answer.
            cmd = await run_in_threadpool(
                record_command, db, vehicle, minutes, operator.name, time.time()
            )
            log.info("command recorded", vehicle=vehicle, id=cmd["id"], operator=operator.name)
            return JSONResponse(cmd, status_code=202)
        s = sender()
        if not await run_in_threadpool(s.connected.wait, CONNECT_WAIT_S):
            raise HTTPException(503, "broker not reachable")
        try:
            cmd = await run_in_threadpool(s.live_tracking, vehicle, minutes, operator.name)
        except ConnectionError as exc:
            raise HTTPException(503, str(exc)) from None
        return JSONResponse(cmd, status_code=202)

    @app.get(
        "/api/v1/vehicles/{vehicle}/commands",
        summary="A vehicle's latest commands and their acknowledgements",
    )
    async def get_commands(vehicle: str, operator=admin):
        if vehicle_id_problem(vehicle):
            raise HTTPException(422, "not a vehicle id")
        return JSONResponse(await run_in_threadpool(commands_of, db, vehicle))

    return lazy if settings.mqtt else None
