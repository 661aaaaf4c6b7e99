"""HTTP ingest: `POST /api/v1/records` with a per-vehicle bearer token.

The body is a wire batch (fleet.schema). Answers:
- 200 once the valid records are committed (the gateway may then drop them from its outbox);
  the body says how many were new, how many were duplicates, and which were rejected and why.
- 422 when the batch held records but none was valid (resending it cannot help).
- 400 unreadable JSON or envelope, 413 oversize, 401 bad or missing token.
- 503 when the database could not commit: nothing was stored, send again later.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.models import IngestResult
from gyrogate.fleet.rejects import RejectCounter
from gyrogate.fleet.schema import Limits, Reject, validate_batch
from gyrogate.log import get_logger

log = get_logger("gyrogate.fleet.http")
WHOLE_PAYLOAD_STATUS = {"oversize": 413, "bad_json": 400, "bad_envelope": 400}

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


def _rejects_json(rejects: list[Reject]) -> list[dict]:
    return [{"index": r.index, "reason": r.reason, "detail": r.detail} for r in rejects]


def make_router(db: FleetDB, limits: Limits, counter: RejectCounter) -> APIRouter:
    router = APIRouter()

    @router.post(
        "/api/v1/records",
        response_model=IngestResult,
        summary="Ingest a batch of heading records of the token's vehicle",
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {"application/json": {"schema": BODY_SCHEMA}},
                "description": "a JSON array of heading records (also {'records': [...]} or "
                "one record); every record's vehicle must be the token's",
            },
            "security": [{"bearer": []}],
        },
        responses={
            400: {"description": "not JSON, or not an array of records"},
            401: {"description": "missing or invalid bearer token"},
            413: {"description": "payload too large"},
            422: {"description": "no record of the batch was valid"},
            503: {"description": "database unavailable; nothing stored"},
        },
    )
    async def post_records(request: Request) -> JSONResponse:
        auth = request.headers.get("authorization", "")
        scheme, _, token = auth.partition(" ")
        vehicle = None
        if scheme.lower() == "bearer" and token:
            vehicle = await run_in_threadpool(db.verify_token, token.strip())
        if vehicle is None:
            return JSONResponse(
                {"detail": "missing or invalid bearer token"},
                status_code=401,
                headers={"WWW-Authenticate": "Bearer"},
            )
        declared = request.headers.get("content-length", "")
        if declared.isdigit() and int(declared) > limits.max_payload_bytes:
            result_rejects = [Reject("oversize", f"{declared} bytes > {limits.max_payload_bytes}")]
            counter.add(result_rejects, vehicle, "http")
            return JSONResponse({"rejected": _rejects_json(result_rejects)}, status_code=413)
        body = b""
        async for chunk in request.stream():
            body += chunk
            if len(body) > limits.max_payload_bytes:
                break
        result = validate_batch(body, vehicle, limits)
        if result.rejects:
            counter.add(result.rejects, vehicle, "http")
        whole = [r for r in result.rejects if r.index is None]
        if whole:
            status = WHOLE_PAYLOAD_STATUS.get(whole[0].reason, 400)
            return JSONResponse({"rejected": _rejects_json(whole)}, status_code=status)
        try:
            stored = await run_in_threadpool(db.store, result.rows)
        except Exception as exc:  # store() raises only what a resend may cure
            log.error("database write failed", error=repr(exc)[:300], vehicle=vehicle)
            return JSONResponse({"detail": "database unavailable"}, status_code=503)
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
        body_out = {
            "accepted": accepted,
            "inserted": stored.inserted,
            "duplicates": stored.duplicates,
            "rejected": _rejects_json(result.rejects),
        }
        status = 422 if result.rejects and not accepted else 200
        return JSONResponse(body_out, status_code=status)

    return router
