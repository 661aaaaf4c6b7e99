"""The fleet server's HTTP application: ingest, query API, live stream and live page.

Every endpoint reads the database, never process memory, so any number of these servers (and
of MQTT workers) can run behind a load balancer on one database. Everything but `/healthz` and
the vehicles' ingest needs an operator credential (fleet/web_auth.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from datetime import UTC, datetime
from pathlib import Path

from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi.responses import HTMLResponse, JSONResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from gyrogate import __version__
from gyrogate.fleet.commands import add_command_routes
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.edr import EdrFleetStore, add_edr_routes
from gyrogate.fleet.events import EventStore, add_event_routes
from gyrogate.fleet.groups import visible_vehicles
from gyrogate.fleet.http_ingest import make_router
from gyrogate.fleet.live import live_page
from gyrogate.fleet.models import Heading, State, Vehicle
from gyrogate.fleet.operators import Operator, list_operators
from gyrogate.fleet.rejects import RejectCounter
from gyrogate.fleet.schema import VEHICLE_RE, Limits, parse_time
from gyrogate.fleet.settings import FleetSettings
from gyrogate.fleet.vehicle_page import vehicle_page
from gyrogate.fleet.web_auth import OperatorAuth
from gyrogate.fleet.wire_decode import with_encodings
from gyrogate.log import get_logger

log = get_logger("gyrogate.fleet.app")
HEARTBEAT_S = 15.0
STREAM_RECHECK_S = 30.0  # an open stream ends this soon after its session or token is gone
LOOKBACK_S = 5.0
T_PARAM_MAX_S = 253402300799.0  # 9999-12-31T23:59:59Z, the last second a datetime holds
STATIC_DIR = Path(__file__).parent / "static"


def _time_param(text: str | None, name: str) -> float | None:
    """ISO-8601 UTC or Unix seconds in [0, T_PARAM_MAX_S]; anything else is a 422."""
    if text is None or text == "":
        return None
    try:
        value = float(text)
    except ValueError:
        try:
            value = parse_time(text)
        except ValueError:
            raise HTTPException(
                422, f"{name}: ISO-8601 UTC or Unix seconds, got {text[:40]!r}"
            ) from None
    # float() also takes nan, inf and 1e20, which no timestamp column can hold.
    if not math.isfinite(value) or not 0.0 <= value <= T_PARAM_MAX_S:
        raise HTTPException(
            422, f"{name}: Unix seconds in [0, {T_PARAM_MAX_S:.0f}], got {text[:40]!r}"
        )
    return value


def _sse(event: str, data) -> bytes:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


def _page(page: str, csp: str) -> HTMLResponse:
    headers = {"Cache-Control": "no-store", "X-Frame-Options": "DENY"}
    return HTMLResponse(page, headers={**headers, "Content-Security-Policy": csp})


def create_app(db: FleetDB, settings: FleetSettings | None = None) -> FastAPI:
    settings = settings or FleetSettings()
    limits = Limits(settings.max_payload_bytes, settings.max_records, settings.max_future_s)
    counter = RejectCounter(settings.reject_log_interval_s)

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI):
        # HTTP rejects go to the rejects table like the MQTT workers' (one write per interval).
        async def flush_loop() -> None:
            while True:
                await asyncio.sleep(settings.reject_flush_s)
                await run_in_threadpool(counter.flush_to, db)

        task = asyncio.create_task(flush_loop())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            await run_in_threadpool(counter.flush_to, db)

    app = FastAPI(
        lifespan=lifespan,
        title="gyrogate fleet server",
        version=__version__,
        description="Ingest of heading records from gyrogate gateways, query API and live view.",
        docs_url=None,  # the Swagger UI loads from a CDN; /openapi.json is served
        redoc_url=None,
        openapi_url=None,  # served below, behind the operator check
    )
    app.state.db = db
    app.state.rejects = counter
    auth = OperatorAuth(db, settings)
    api_operator, page_operator, admin_operator = auth.dependencies()
    reader = [Depends(api_operator)]
    # the downlink (fleet.commands)
    edr_acks = add_command_routes(app, db, settings, admin_operator)
    app.include_router(make_router(db, settings, limits, counter, edr_acks))
    app.include_router(auth.router())

    def check_vehicle(vehicle: str) -> None:
        if not VEHICLE_RE.fullmatch(vehicle):
            raise HTTPException(422, "not a vehicle id")

    async def seen_by(operator: Operator | Request) -> frozenset[str] | None:
        """The vehicles an operator (or a request's, see web_auth) sees; None: all."""
        if isinstance(operator, Request):
            operator = operator.state.operator
        return await run_in_threadpool(visible_vehicles, db, operator)

    async def check_visible(operator: Operator | Request, vehicle: str) -> None:
        check_vehicle(vehicle)
        seen = await seen_by(operator)
        if seen is not None and vehicle not in seen:
            # As for a vehicle that does not exist: another group's ids are not told.
            raise HTTPException(404, f"no vehicle {vehicle}")

    @app.get(
        "/api/v1/vehicles",
        response_model=list[Vehicle],
        summary="The vehicles the operator sees (all, for an admin)",
        dependencies=reader,
    )
    async def get_vehicles(request: Request):
        seen = await seen_by(request)
        listed = await run_in_threadpool(db.vehicles)
        visible = [v for v in listed if seen is None or v["vehicle"] in seen]
        # + each vehicle's uplink encoding (fleet.wire_decode)
        return JSONResponse(await run_in_threadpool(lambda: with_encodings(db, visible)))

    add_event_routes(app, EventStore(db.engine), reader, check_visible)  # fleet.events
    add_edr_routes(app, EdrFleetStore(db.engine), reader, check_visible)  # fleet.edr

    @app.get(
        "/api/v1/vehicles/{vehicle}/latest",
        response_model=State,
        summary="A vehicle's newest record",
        responses={404: {"description": "no record of this vehicle, or not the operator's"}},
        dependencies=reader,
    )
    async def get_latest(vehicle: str, request: Request):
        await check_visible(request, vehicle)
        state = await run_in_threadpool(db.latest, vehicle)
        if state is None:
            raise HTTPException(404, f"no record of {vehicle}")
        return JSONResponse(state)

    @app.get(
        "/api/v1/vehicles/{vehicle}/track",
        response_model=list[Heading],
        summary="A vehicle's records with start <= t < end, in time order",
        responses={404: {"description": "not a vehicle the operator sees"}},
        dependencies=reader,
    )
    async def get_track(
        vehicle: str,
        request: Request,
        start: str | None = Query(None, description="ISO-8601 UTC or Unix s; default: open"),
        end: str | None = Query(None, description="ISO-8601 UTC or Unix s; default: open"),
        limit: int = Query(10_000, ge=1, le=100_000, description="most records returned"),
    ):
        await check_visible(request, vehicle)
        start_s, end_s = _time_param(start, "start"), _time_param(end, "end")
        rows = await run_in_threadpool(db.track, vehicle, start_s, end_s, limit)
        return JSONResponse(rows)

    @app.get(
        "/api/v1/stream",
        summary="Server-sent events: 'snapshot' (all states and statuses), then 'state' per "
        "new latest record and 'status' per gateway online/offline change",
        response_class=StreamingResponse,
        dependencies=reader,
    )
    async def stream(request: Request):
        operator = request.state.operator

        def mine(items: list[dict], seen: frozenset[str] | None) -> list[dict]:
            return items if seen is None else [x for x in items if x["vehicle"] in seen]

        async def events():
            seen = await seen_by(operator)
            states, _ = await run_in_threadpool(db.latest_since, None)
            links = await run_in_threadpool(db.statuses_since, None)
            states, links = mine(states, seen), mine(links, seen)
            yield _sse(
                "snapshot", {"server_time": time.time(), "states": states, "statuses": links}
            )
            # Rows are stamped just before their commit, so a slow commit can land behind a
            # stamp already seen: look back LOOKBACK_S and send only what changed.
            sent = {st["vehicle"]: (st["t"], st["seq"]) for st in states}
            sent_links = {ln["vehicle"]: ln["received_at"] for ln in links}
            last_beat = last_check = time.monotonic()
            while not await request.is_disconnected():
                if time.monotonic() - last_check >= STREAM_RECHECK_S:
                    if await auth.identify(request) is None:
                        return  # logged out, session expired or token revoked
                    seen = await seen_by(operator)  # group changes take effect here
                    last_check = time.monotonic()
                await asyncio.sleep(settings.live_poll_s)
                since = datetime.fromtimestamp(time.time() - LOOKBACK_S, tz=UTC)
                try:
                    states, _ = await run_in_threadpool(db.latest_since, since)
                    links = await run_in_threadpool(db.statuses_since, since)
                    states, links = mine(states, seen), mine(links, seen)
                except Exception as exc:
                    log.error("live stream query failed", error=repr(exc))
                    continue
                for st in states:
                    if sent.get(st["vehicle"]) != (st["t"], st["seq"]):
                        sent[st["vehicle"]] = (st["t"], st["seq"])
                        yield _sse("state", st)
                for ln in links:
                    if sent_links.get(ln["vehicle"]) != ln["received_at"]:
                        sent_links[ln["vehicle"]] = ln["received_at"]
                        yield _sse("status", ln)
                if time.monotonic() - last_beat >= HEARTBEAT_S:
                    yield _sse("heartbeat", {"server_time": time.time()})
                    last_beat = time.monotonic()

        return StreamingResponse(
            events(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    @app.get(
        "/api/v1/rejects",
        summary="Rejected records and messages by reason since the database was created "
        "(MQTT and HTTP; added every reject_flush_s); of the operator's vehicles only when "
        "groups restrict what he sees",
        dependencies=reader,
    )
    async def get_rejects(request: Request):
        seen = await seen_by(request)
        return JSONResponse({"totals": await run_in_threadpool(db.reject_totals, seen)})

    @app.get(
        "/api/v1/operators",
        summary="Operator accounts and their number of API tokens (admin role)",
        dependencies=[Depends(admin_operator)],
    )
    async def get_operators():
        return JSONResponse(await run_in_threadpool(list_operators, db))

    @app.get(
        "/live",
        response_class=HTMLResponse,
        summary="Live page of the fleet (without a session: a redirect to /login)",
    )
    async def live(request: Request):
        operator = await page_operator(request)
        page, csp = live_page(operator.name, operator.csrf, settings)
        return _page(page, csp)

    @app.get(
        "/vehicle/{vehicle}",
        response_class=HTMLResponse,
        summary="A vehicle's heading, GPS course, speed and states over the last minutes "
        "(without a session: a redirect to /login)",
    )
    async def vehicle(vehicle: str, request: Request):
        operator = await page_operator(request)
        check_vehicle(vehicle)
        await check_visible(operator, vehicle)
        page, csp = vehicle_page(vehicle, operator.name, settings, operator.csrf)
        return _page(page, csp)

    # Leaflet (fleet/static/leaflet, BSD-2-Clause): public files, no fleet data in them.
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/openapi.json", include_in_schema=False, dependencies=reader)
    async def openapi():
        return JSONResponse(app.openapi())

    @app.get("/healthz", summary="Liveness and the server clock")
    async def healthz():
        return {"ok": True, "time": datetime.now(UTC).isoformat()}

    return app
