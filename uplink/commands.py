"""Commands from the fleet to one vehicle (the downlink), checked in one place.

A command arrives on the vehicle's own command topic `<prefix>/<vehicle>/cmd/<kind>` (the
broker's ACL lets a vehicle read only its own, fleet/broker_auth.py), retained and with an
MQTT v5 message expiry, so that a car offline when it was given gets it when it reconnects
and a stale one is dropped by the broker. Its payload is JSON:

    {"v": 1, "id": "<1-64 chars>", "vehicle": "<this vehicle>", "kind": "live_tracking",
     "until_unix_s": <end of live tracking, Unix s>}

`CommandDesk.handle(topic, payload)` validates it (version, id, vehicle, kind, the topic's
kind, a time still ahead and at most MAX_LIVE_S ahead), applies an accepted one (live
tracking: the record policy saves every candidate until `until_unix_s`, then falls back by
itself), and returns the acknowledgement to publish on `<prefix>/<vehicle>/ack`:
`{"v": 1, "id": ..., "vehicle": ..., "accepted": bool, "reason": ..., "t_unix_s": ...}`.
A car on HTTP gets the same object in the `commands` list of the fleet's ingest answer
(uplink/http.py); `CommandDesk.handle_message(obj)` puts it through the same checks and
`handle_async`, as if it had come on its kind's topic, and the acknowledgement goes back as
the body of `POST /api/v1/command-acks`. The `edr_ack` of a window sent over HTTP comes that
way too, in the answer to its last part or to any later request.

The fleet's acknowledgement of an event data recorder window, once it stored every chunk
(fleet/edr.py), is the command `edr_ack` on `<prefix>/<vehicle>/cmd/edr-ack/<edr_id>` (a
topic per window, so that the retained acknowledgements of several windows all wait for a
car that is offline): `{"v": 1, "id": ..., "vehicle": ..., "kind": "edr_ack", "edr_id": N}`.
`handle_async` applies it through `on_edr_ack(edr_id)` (the uplink: `EdrUploadQueue
.acknowledge` on the storage thread), which frees the window for the recorder's retention;
an id this car does not hold is refused as `unknown_edr`, counted; one acknowledged before
(a retained copy after a reconnect) is accepted again and changes nothing.
A refused command (unknown kind, malformed, expired, another vehicle's) is counted by reason,
logged once per reason per minute, and shown in the publisher's status (`gyrogate status`).
The same command id seen again (a retained copy after a reconnect) is applied again, which
changes nothing, and acknowledged again.
"""

from __future__ import annotations

import json
import math
import sqlite3
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from typing import Any

from gyrogate.log import get_logger
from gyrogate.vehicle_id import vehicle_id_problem

log = get_logger(__name__)

COMMAND_VERSION = 1
KINDS = ("live_tracking", "edr_ack")
EDR_ID_MAX = 2**63 - 1
MAX_LIVE_S = 4 * 3600.0  # longest live tracking a command may ask for
MAX_PAYLOAD_BYTES = 1024
ID_MAX = 64
LOG_INTERVAL_S = 60.0


class CommandRefused(ValueError):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def parse_command(
    payload: bytes, topic_kind: str, vehicle: str, now_unix_s: float
) -> dict[str, Any]:
    """The command as a dict, or CommandRefused with one of: oversize, malformed,
    bad_version, wrong_vehicle, unknown_kind, expired, too_long. topic_kind: the topic's
    level after `cmd/` (`live-tracking`, `edr-ack`)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise CommandRefused("oversize", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        obj = json.loads(payload)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise CommandRefused("malformed", f"not JSON: {exc}"[:200]) from None
    if not isinstance(obj, dict):
        raise CommandRefused("malformed", "not a JSON object")
    if obj.get("v") != COMMAND_VERSION:
        raise CommandRefused("bad_version", f"v={obj.get('v')!r}, expected {COMMAND_VERSION}")
    cid = obj.get("id")
    if not isinstance(cid, str) or not 1 <= len(cid) <= ID_MAX or not cid.isprintable():
        raise CommandRefused("malformed", f"id must be 1-{ID_MAX} printable characters")
    if obj.get("vehicle") != vehicle:
        raise CommandRefused("wrong_vehicle", f"for {obj.get('vehicle')!r}, this is {vehicle!r}")
    kind = obj.get("kind")
    if kind not in KINDS or kind != topic_kind.replace("-", "_"):
        raise CommandRefused("unknown_kind", f"kind {kind!r} on topic .../cmd/{topic_kind}")
    if kind == "edr_ack":
        edr_id = obj.get("edr_id")
        if isinstance(edr_id, bool) or not isinstance(edr_id, int) or not 1 <= edr_id <= EDR_ID_MAX:
            raise CommandRefused("malformed", f"edr_id must be a positive integer, got {edr_id!r}")
        return {"id": cid, "kind": kind, "edr_id": edr_id}
    until = obj.get("until_unix_s")
    if isinstance(until, bool) or not isinstance(until, int | float) or not math.isfinite(until):
        raise CommandRefused("malformed", f"until_unix_s must be a number, got {until!r}")
    if until <= now_unix_s:
        raise CommandRefused("expired", f"until_unix_s={until} is past (now {now_unix_s:.0f})")
    if until - now_unix_s > MAX_LIVE_S:
        raise CommandRefused(
            "too_long", f"live tracking for {until - now_unix_s:.0f} s > {MAX_LIVE_S:.0f} s"
        )
    return {"id": cid, "kind": kind, "until_unix_s": float(until)}


class CommandDesk:
    """Validates, applies and acknowledges the vehicle's commands; counts and logs refusals.

    on_live_tracking(until_unix_s): what live tracking does (the daemon: the record
    policy's go_live); None until the daemon sets it (a command is then refused as
    `unavailable`, so that the fleet does not believe it applied)."""

    def __init__(self, vehicle: str, clock: Callable[[], float] = time.time) -> None:
        if vehicle_id_problem(vehicle):
            raise ValueError(vehicle_id_problem(vehicle))
        self.vehicle = vehicle
        self.clock = clock
        self.on_live_tracking: Callable[[float], None] | None = None
        # edr_id -> "acknowledged", "already" or "unknown" (storage.edr_upload)
        self.on_edr_ack: Callable[[int], Awaitable[str]] | None = None
        self.edr_acks = 0
        self.accepted = 0
        self.refused: Counter[str] = Counter()
        self.last_refused: str | None = None
        self.live_until_unix_s: float | None = None
        self._logged: dict[str, float] = {}

    def handle(self, topic: str, payload: bytes) -> dict[str, Any]:
        """The acknowledgement (a dict to publish as JSON) of one command message that
        needs no waiting (live tracking; an edr_ack is refused here: handle_async)."""
        now = self.clock()
        cid = None
        try:
            cmd = parse_command(payload, _topic_kind(topic), self.vehicle, now)
            cid = cmd["id"]
            if cmd["kind"] != "live_tracking":
                raise CommandRefused("unavailable", f"{cmd['kind']} needs handle_async")
            self._live_tracking(cmd)
        except CommandRefused as exc:
            return self._refused(topic, payload, cid, exc, now)
        self.accepted += 1
        return self._ack(cid, True, "", now)

    async def handle_message(self, obj: object) -> dict[str, Any]:
        """The acknowledgement of one command that came as a parsed JSON value (an item of an
        HTTP answer's `commands`) rather than as an MQTT message: the same checks and the
        same application (handle_async: an edr_ack waits for the recorder's file), as if it
        had come on its own kind's topic."""
        kind = obj.get("kind") if isinstance(obj, dict) else None
        topic_kind = kind.replace("_", "-") if isinstance(kind, str) else ""
        # Anything json.loads made, json.dumps writes back (NaN included: refused as such).
        payload = json.dumps(obj, separators=(",", ":")).encode()
        return await self.handle_async(f"http/cmd/{topic_kind}", payload)

    async def handle_async(self, topic: str, payload: bytes) -> dict[str, Any]:
        """As handle, for every kind: an edr_ack waits for the recorder's file."""
        now = self.clock()
        cid = None
        try:
            cmd = parse_command(payload, _topic_kind(topic), self.vehicle, now)
            cid = cmd["id"]
            if cmd["kind"] == "edr_ack":
                await self._edr_ack(cmd)
            else:
                self._live_tracking(cmd)
        except CommandRefused as exc:
            return self._refused(topic, payload, cid, exc, now)
        self.accepted += 1
        return self._ack(cid, True, "", now)

    def _live_tracking(self, cmd: dict[str, Any]) -> None:
        if self.on_live_tracking is None:
            raise CommandRefused("unavailable", "the daemon takes no live tracking yet")
        self.on_live_tracking(cmd["until_unix_s"])
        self.live_until_unix_s = cmd["until_unix_s"]
        log.info("uplink.live_tracking", id=cmd["id"], until_unix_s=cmd["until_unix_s"])

    async def _edr_ack(self, cmd: dict[str, Any]) -> None:
        if self.on_edr_ack is None:
            raise CommandRefused("unavailable", "no event data recorder here")
        try:
            outcome = await self.on_edr_ack(cmd["edr_id"])
        except (sqlite3.Error, OSError, TimeoutError) as exc:
            raise CommandRefused("unavailable", f"recorder's file: {exc}") from None
        if outcome == "unknown":
            raise CommandRefused("unknown_edr", f"no window {cmd['edr_id']} here")
        self.edr_acks += 1

    def _refused(
        self, topic: str, payload: bytes, cid: str | None, exc: CommandRefused, now: float
    ) -> dict[str, Any]:
        self.refused[exc.reason] += 1
        self.last_refused = str(exc)[:200]
        if now - self._logged.get(exc.reason, -math.inf) >= LOG_INTERVAL_S:
            self._logged[exc.reason] = now
            log.warning("uplink.command_refused", topic=topic, reason=str(exc)[:200])
        if cid is None:
            cid = _id_of(payload)
        return self._ack(cid, False, exc.reason, now)

    def _ack(self, cid: str | None, accepted: bool, reason: str, now: float) -> dict[str, Any]:
        return {
            "v": COMMAND_VERSION,
            "id": cid,
            "vehicle": self.vehicle,
            "accepted": accepted,
            "reason": reason or None,
            "t_unix_s": round(now, 3),
        }

    def status(self) -> dict[str, Any]:
        live = self.live_until_unix_s
        return {
            "accepted": self.accepted,
            "edr_acks": self.edr_acks,
            "refused": dict(self.refused),
            "last_refused": self.last_refused,
            "live_until_unix_s": live if live is not None and live > self.clock() else None,
        }


def _topic_kind(topic: str) -> str:
    """The level after `cmd/`: `.../cmd/live-tracking`, `.../cmd/edr-ack/<edr_id>`."""
    _head, sep, tail = topic.partition("/cmd/")
    return tail.split("/", 1)[0] if sep else topic.rpartition("/")[2]


def _id_of(payload: bytes) -> str | None:
    """The id of a refused command when it has a usable one (for its acknowledgement)."""
    try:
        cid = json.loads(payload).get("id")
    except (ValueError, UnicodeDecodeError, RecursionError, AttributeError):
        return None
    return cid if isinstance(cid, str) and 1 <= len(cid) <= ID_MAX and cid.isprintable() else None
