"""HTTP ingest: `POST /api/v1/records`, `POST /api/v1/events`, `POST /api/v1/edr` and
`POST /api/v1/command-acks`, each with the vehicle's bearer token (the token, not the body,
says who the vehicle is).

Records: the body is a wire batch (fleet.schema). Events: a JSON array of driving-event
messages, checked and stored by fleet/events.py exactly as those of the MQTT event topic, and
answered like records (`accepted`, `inserted`, `duplicates`, `rejected` with each refused
event's index; 422 when none was valid). A 2xx answer to records or events carries, when
there are any, the commands waiting for the vehicle (`"commands": [...]`, each the JSON
object of its MQTT command topic, fleet/commands.py `pending_commands`); the car answers each
with the acknowledgement it would publish on MQTT, as the body of `POST /api/v1/command-acks`
(200 `{"recorded": bool}`; 400 not an acknowledgement).

EDR: the body is one message of the event data recorder's upload (CBOR, gyrogate.edr_wire),
the very bytes of the car's MQTT edr topic: checked with `parse_edr` against the token's
vehicle and stored by `EdrFleetStore` as the MQTT worker does (fleet/edr.py); 200
`{"stored": true, "complete": bool}` (+ `commands`) once committed, a part already there
included; a refused message is counted with its `edr_<reason>` and answered 413 (oversize),
400 (not CBOR) or 422 (any other reason). When the message makes its window whole, the
`edr_ack` command is written to the command store (`record_edr_ack`) in the same request,
so the answer already carries it, and, with a broker configured, published as the MQTT
worker does (`edr_acks`). The car's accepting answer to it, on `command-acks`, is
recorded on the window too (`car_acked`), and the retained edr_ack on the broker cleared.

Answers to records:
- 200 once the valid records are committed (the gateway may then drop them from its outbox);
  the body says how many were new, how many were duplicates, and which were rejected and why.
- 422 when the batch held records but none was valid (resending it cannot help).
- 400 unreadable JSON or envelope, 413 oversize, 401 bad or missing token.
- 408 when the body did not arrive within `http_body_timeout_s`.
- 429 when this client address sent too many refused tokens lately, or too many token
  checks are waiting for a hashing slot (Retry-After says when to come back).
- 503 when the database could not commit: nothing was stored, send again later.

A token check that must hash (scrypt, ~50 ms of a core: not cached as verified or refused)
is what an unauthenticated client can make expensive, so it is bounded: at most
`auth_hash_concurrency` hash at once (the threads of the query API stay free), at most
`auth_queue_max` wait, and each client address may have `auth_failures_per_min` tokens
refused (token bucket, `auth_failures_burst` at once) before it gets 429 without a check.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from sqlalchemy.exc import SQLAlchemyError
from starlette.concurrency import run_in_threadpool

from gyrogate.fleet.command_store import (
    AckInvalid,
    pending_commands,
    record_ack,
    record_edr_ack,
)
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.edr import EdrFleetStore, edr_ack_answered, parse_edr
from gyrogate.fleet.events import EventStore, parse_events
from gyrogate.fleet.models import IngestResult
from gyrogate.fleet.rejects import RejectCounter
from gyrogate.fleet.schema import Limits, Reject
from gyrogate.fleet.settings import FleetSettings
from gyrogate.fleet.wire_decode import EncodingLog, validate_payload
from gyrogate.log import get_logger

log = get_logger("gyrogate.fleet.http")
T = TypeVar("T")
WHOLE_PAYLOAD_STATUS = {"oversize": 413, "bad_json": 400, "bad_envelope": 400}
EDR_REJECT_STATUS = {"edr_oversize": 413, "edr_bad_cbor": 400}  # any other: 422

# Heading is in the components through the track endpoint's response model.
BODY_SCHEMA = {
    "oneOf": [
        {"type": "array", "items": {"$ref": "#/components/schemas/Heading"}},
        {
            "type": "object",
            "properties": {
                "records": {"type": "array", "items": {"$ref": "#/components/schemas/Heading"}}
            },
            "required": ["records"],
        },
        {"$ref": "#/components/schemas/Heading"},
    ]
}


# What any request of a vehicle may get back (each endpoint adds its own).
VEHICLE_RESPONSES: dict[int | str, dict] = {
    401: {"description": "missing or invalid bearer token"},
    408: {"description": "the body came too slowly"},
    413: {"description": "payload too large"},
    429: {"description": "too many refused tokens, or token checks busy: retry later"},
    503: {"description": "database unavailable; nothing stored"},
}


def vehicle_request(content: dict, description: str) -> dict:
    """The OpenAPI of a vehicle's request: its body (`content` by media type) and the
    bearer token."""
    return {
        "requestBody": {"required": True, "content": content, "description": description},
        "security": [{"bearer": []}],
    }


def _rejects_json(rejects: list[Reject]) -> list[dict]:
    return [{"index": r.index, "reason": r.reason, "detail": r.detail} for r in rejects]


class FailureLimiter:
    """A token bucket of refused tokens per client address: `per_min` a minute, `burst`
    at once. Bounded: beyond `max_clients` addresses the buckets start over."""

    def __init__(
        self,
        per_min: float,
        burst: int,
        max_clients: int = 100_000,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.rate_per_s = per_min / 60.0
        self.burst = float(burst)
        self.max_clients = max_clients
        self._clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # client -> (level, at)

    def _level(self, client: str) -> float:
        level, at = self._buckets.get(client, (self.burst, self._clock()))
        return min(self.burst, level + (self._clock() - at) * self.rate_per_s)

    def allowed(self, client: str) -> bool:
        return self._level(client) >= 1.0

    def failed(self, client: str) -> None:
        if client not in self._buckets and len(self._buckets) >= self.max_clients:
            self._buckets.clear()
        self._buckets[client] = (self._level(client) - 1.0, self._clock())


class TokenGate:
    """Bearer token checks with a bounded cost (see the module doc); asyncio, one loop."""

    def __init__(self, db: FleetDB, settings: FleetSettings):
        self.db = db
        # Checks hashing or waiting to hash at the most; beyond, 429 at once.
        self.in_check_max = settings.auth_hash_concurrency + settings.auth_queue_max
        self.failures = FailureLimiter(settings.auth_failures_per_min, settings.auth_failures_burst)
        self._slots = asyncio.Semaphore(settings.auth_hash_concurrency)
        self._waiting = 0

    async def check(self, token: str, client: str) -> tuple[str | None, int]:
        """(vehicle, 200), or (None, 401 | 429)."""
        known = self.db.cached_token(token)
        if known is None:
            if not self.failures.allowed(client):
                return None, 429
            if self._waiting >= self.in_check_max:
                return None, 429
            self._waiting += 1
            try:
                async with self._slots:
                    known = await run_in_threadpool(self.db.verify_token, token) or False
            finally:
                self._waiting -= 1
        if known is False:
            self.failures.failed(client)
            return None, 401
        return known, 200


class EdrAckTopic(Protocol):
    """The retained edr_ack on the broker (fleet.commands.LazySender)."""

    def edr_ack(self, vehicle: str, edr_id: int) -> None: ...

    def clear_edr_ack(self, vehicle: str, edr_id: int) -> None: ...


def make_router(
    db: FleetDB,
    settings: FleetSettings,
    limits: Limits,
    counter: RejectCounter,
    edr_acks: EdrAckTopic | None = None,
) -> APIRouter:
    """edr_acks: with a broker, the retained edr_ack of a window made whole over HTTP, as
    the MQTT worker publishes it, and its clearing once the car answered it over HTTP;
    called from worker threads after the database has the command or the answer."""
    router = APIRouter()
    gate = TokenGate(db, settings)
    encodings = EncodingLog(db)  # JSON or CBOR, per vehicle (fleet.wire_decode)
    event_store = EventStore(db.engine)  # the MQTT worker's table and insert (fleet.events)
    edr_store = EdrFleetStore(db.engine)  # the MQTT worker's tables and inserts (fleet.edr)

    def store_edr(messages: list[dict]) -> bool:
        """Store checked EDR messages; the windows made whole get their edr_ack. True when
        the message's window is whole."""
        complete = edr_store.store(messages)
        for vehicle, edr_id in complete:
            record_edr_ack(db, vehicle, edr_id, time.time())
            edr_store.ack_sent(vehicle, edr_id)
            if edr_acks is not None:
                edr_acks.edr_ack(vehicle, edr_id)
        return bool(complete)

    @router.post(
        "/api/v1/records",
        response_model=IngestResult,
        summary="Ingest a batch of heading records of the token's vehicle",
        openapi_extra=vehicle_request(
            {
                "application/json": {"schema": BODY_SCHEMA},
                "application/cbor": {"description": "a CBOR record batch (docs/wire.md)"},
            },
            "a JSON array of heading records (also {'records': [...]} or "
            "one record); every record's vehicle must be the token's",
        ),
        responses={
            **VEHICLE_RESPONSES,
            400: {"description": "not JSON, or not an array of records"},
            422: {"description": "no record of the batch was valid"},
        },
    )
    async def post_records(request: Request) -> JSONResponse:
        got = await vehicle_body(request)
        if isinstance(got, JSONResponse):
            return got
        vehicle, body = got
        encoding, result = validate_payload(body, vehicle, limits)
        if result.rejects:
            counter.add(result.rejects, vehicle, "http")
        whole = [r for r in result.rejects if r.index is None]
        if whole:
            status = WHOLE_PAYLOAD_STATUS.get(whole[0].reason, 400)
            return JSONResponse({"rejected": _rejects_json(whole)}, status_code=status)
        stored = await committed(db.store, result.rows, "database write failed", vehicle)
        if isinstance(stored, JSONResponse):
            return stored
        if stored.unstorable_rows:
            # Refused by the database for good: answered like invalid records, so the
            # gateway drops them instead of resending them forever.
            index_of = {id(row): i for i, row in zip(result.row_indexes, result.rows, strict=True)}
            refused = [
                Reject("unstorable", why, index_of.get(id(row)))
                for row, why in stored.unstorable_rows
            ]
            counter.add(refused, vehicle, "http")
            result.rejects = sorted([*result.rejects, *refused], key=lambda r: r.index or 0)
        accepted = len(result.rows) - len(stored.unstorable_rows)
        if accepted:
            encodings.seen(vehicle, encoding)
            await run_in_threadpool(encodings.flush)
        body_out = {
            "accepted": accepted,
            "inserted": stored.inserted,
            "duplicates": stored.duplicates,
            "rejected": _rejects_json(result.rejects),
        }
        status = 422 if result.rejects and not accepted else 200
        return await answer(body_out, status, vehicle)

    @router.post(
        "/api/v1/events",
        response_model=IngestResult,
        summary="Ingest driving events of the token's vehicle (as on its MQTT event topic)",
        openapi_extra=vehicle_request(
            {"application/json": {"schema": {"type": "array"}}},
            "a JSON array of version-1 event messages "
            "(gyrogate.event_rules); every event's vehicle must be the token's",
        ),
        responses={
            **VEHICLE_RESPONSES,
            400: {"description": "not a JSON array of events"},
            422: {"description": "no event of the array was valid"},
        },
    )
    async def post_events(request: Request) -> JSONResponse:
        got = await vehicle_body(request)
        if isinstance(got, JSONResponse):
            return got
        vehicle, body = got
        rows, rejects = parse_events(body, vehicle)  # the MQTT worker's checks (fleet.events)
        if rejects:
            counter.add(rejects, vehicle, "http")
        whole = [r for r in rejects if r.index is None]
        if whole:
            return JSONResponse({"rejected": _rejects_json(whole)}, status_code=400)
        inserted = await committed(event_store.store, rows, "event write failed", vehicle)
        if isinstance(inserted, JSONResponse):
            return inserted
        body_out = {
            "accepted": len(rows),
            "inserted": inserted,
            "duplicates": len(rows) - inserted,
            "rejected": _rejects_json(rejects),
        }
        return await answer(body_out, 422 if rejects and not rows else 200, vehicle)

    @router.post(
        "/api/v1/edr",
        summary="Ingest one event data recorder message of the token's vehicle (as on its "
        "MQTT edr topic)",
        openapi_extra=vehicle_request(
            {
                "application/cbor": {
                    "description": "an edr_summary or edr_chunk message (docs/wire.md, EDR upload)"
                }
            },
            "one CBOR message of gyrogate.edr_wire; its vehicle must be the token's",
        ),
        responses={
            **VEHICLE_RESPONSES,
            400: {"description": "not one CBOR item"},
            422: {"description": "not a valid message of the token's vehicle"},
        },
    )
    async def post_edr(request: Request) -> JSONResponse:
        got = await vehicle_body(request)
        if isinstance(got, JSONResponse):
            return got
        vehicle, body = got
        messages, rejects = parse_edr(body, vehicle)  # the MQTT worker's check (fleet.edr)
        if rejects:
            counter.add(rejects, vehicle, "http")
            status = EDR_REJECT_STATUS.get(rejects[0].reason, 422)
            return JSONResponse({"rejected": _rejects_json(rejects)}, status_code=status)
        complete = await committed(store_edr, messages, "edr write failed", vehicle)
        if isinstance(complete, JSONResponse):
            return complete
        return await answer({"stored": True, "complete": complete}, 200, vehicle)

    @router.post(
        "/api/v1/command-acks",
        summary="A vehicle's acknowledgement of a command (as on its MQTT ack topic)",
        openapi_extra=vehicle_request(
            {"application/json": {"schema": {"type": "object"}}},
            'the acknowledgement uplink/commands.py makes: {"v": 1, "id", '
            '"vehicle", "accepted", "reason", "t_unix_s"}',
        ),
        responses={
            **VEHICLE_RESPONSES,
            400: {"description": "not an acknowledgement of this vehicle"},
        },
    )
    async def post_command_ack(request: Request) -> JSONResponse:
        got = await vehicle_body(request)
        if isinstance(got, JSONResponse):
            return got
        vehicle, body = got
        try:
            acked = await run_in_threadpool(record_ack, db, vehicle, body, time.time())
            for _, edr_id in edr_ack_answered(body, vehicle) if acked else []:
                await run_in_threadpool(edr_store.car_acked, vehicle, edr_id)
                if edr_acks is not None:
                    await run_in_threadpool(edr_acks.clear_edr_ack, vehicle, edr_id)
        except AckInvalid as exc:
            bad = [Reject("bad_ack", f"command acknowledgement: {exc}")]
            counter.add(bad, vehicle, "http")
            return JSONResponse({"rejected": _rejects_json(bad)}, status_code=400)
        except SQLAlchemyError as exc:
            log.error("acknowledgement not recorded", error=repr(exc)[:300], vehicle=vehicle)
            return JSONResponse({"detail": "database unavailable"}, status_code=503)
        return JSONResponse({"recorded": acked is not None})

    async def committed(
        store: Callable[[list[Any]], T], items: list[Any], what: str, vehicle: str
    ) -> T | JSONResponse:
        """store(items) on a worker thread, or the 503 answer when it failed."""
        try:
            return await run_in_threadpool(store, items)
        except Exception as exc:  # any failure to commit: nothing stored, the gateway resends
            log.error(what, error=repr(exc)[:300], vehicle=vehicle)
            return JSONResponse({"detail": "database unavailable"}, status_code=503)

    async def answer(body_out: dict, status: int, vehicle: str) -> JSONResponse:
        """An ingest answer, with the commands waiting for the vehicle when there are any."""
        if 200 <= status < 300:
            try:
                commands = await run_in_threadpool(pending_commands, db, vehicle, time.time())
            except SQLAlchemyError as exc:
                # the stored records stand; the command goes with a later answer
                log.error("pending commands not read", error=repr(exc)[:300], vehicle=vehicle)
                commands = []
            if commands:
                body_out["commands"] = commands
        return JSONResponse(body_out, status_code=status)

    async def vehicle_body(request: Request) -> tuple[str, bytes] | JSONResponse:
        """(the token's vehicle, the body), or the answer that refuses the request."""
        vehicle = await authenticate(request)
        if isinstance(vehicle, JSONResponse):
            return vehicle
        body = await read_body(request, vehicle)
        if isinstance(body, JSONResponse):
            return body
        return vehicle, body

    async def authenticate(request: Request) -> str | JSONResponse:
        """The token's vehicle, or the 401/429 answer."""
        auth = request.headers.get("authorization", "")
        scheme, _, token = auth.partition(" ")
        vehicle, status = None, 401
        if scheme.lower() == "bearer" and token:
            client = request.client.host if request.client else "?"
            vehicle, status = await gate.check(token.strip(), client)
        if status == 429:
            return JSONResponse(
                {"detail": "too many refused tokens or token checks; retry later"},
                status_code=429,
                headers={"Retry-After": "2"},
            )
        if vehicle is None:
            return JSONResponse(
                {"detail": "missing or invalid bearer token"},
                status_code=401,
                headers={"WWW-Authenticate": "Bearer"},
            )
        return vehicle

    async def read_body(request: Request, vehicle: str) -> bytes | JSONResponse:
        """The body (at most max_payload_bytes, within http_body_timeout_s), or the 413/408
        answer."""
        declared = request.headers.get("content-length", "")
        if declared.isdigit() and int(declared) > limits.max_payload_bytes:
            result_rejects = [Reject("oversize", f"{declared} bytes > {limits.max_payload_bytes}")]
            counter.add(result_rejects, vehicle, "http")
            return JSONResponse({"rejected": _rejects_json(result_rejects)}, status_code=413)
        body = b""
        try:
            async with asyncio.timeout(settings.http_body_timeout_s):
                async for chunk in request.stream():
                    body += chunk
                    if len(body) > limits.max_payload_bytes:
                        break
        except TimeoutError:
            return JSONResponse(
                {"detail": f"body not received within {settings.http_body_timeout_s:g} s"},
                status_code=408,
                headers={"Connection": "close"},
            )
        return body

    return router
