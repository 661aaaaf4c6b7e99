"""Operator authentication of the fleet app: bearer tokens for the API, a login page and a
session cookie for the live page.

Every endpoint except `/healthz` and the vehicles' `POST /api/v1/records` (own tokens)
depends on `api_operator` (401 without a credential) or `page_operator` (a redirect to the
login page). The cookie is HttpOnly, SameSite=Strict, and Secure when the request came over
HTTPS. Requests that change state with the cookie (login, logout) must come from the app's
own origin (Origin header, else Sec-Fetch-Site), and logout also carries the session's CSRF
token: a page elsewhere can neither log an operator in as someone else nor out.

A login costs an argon2 hash (tens of ms of a core), so logins hash at most
`auth_hash_concurrency` at once, and refusals are limited per client address and per
operator name (`login_failures_per_min`, burst `login_failures_burst`): beyond, 429 without
a check.
"""

from __future__ import annotations

import asyncio
import hmac
import html
from typing import Annotated
from urllib.parse import parse_qs, quote, urlsplit

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.concurrency import run_in_threadpool

from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.http_ingest import FailureLimiter
from gyrogate.fleet.operators import (
    Operator,
    check_password,
    check_session,
    check_token,
    close_session,
    open_session,
)
from gyrogate.fleet.settings import FleetSettings
from gyrogate.log import get_logger

log = get_logger("gyrogate.fleet.auth")
SESSION_COOKIE = "gyrogate_session"
FORM_MAX_BYTES = 4096
RETRY_AFTER_S = 60
BEARER = HTTPBearer(auto_error=False, description="gyrogate fleet add-operator-token")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)]

LOGIN_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>gyrogate fleet - sign in</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 body{margin:0;font:14px system-ui,sans-serif;background:#10151c;color:#dde3ea;display:flex;
      height:100vh;align-items:center;justify-content:center}
 form{background:#18202a;padding:24px 28px;display:flex;flex-direction:column;gap:10px;width:260px}
 input,button{font:inherit;padding:6px} .bad{color:#ff6b6b;min-height:1em}
</style></head>
<body><form method="post" action="/login">
<h1 style="font-size:16px;margin:0">gyrogate fleet</h1>
<label>operator <input id="name" name="name" autocomplete="username" required autofocus></label>
<label>password <input id="password" name="password" type="password"
 autocomplete="current-password" required></label>
<input type="hidden" name="next" value="{next}">
<button id="signin" type="submit">sign in</button>
<div id="message" class="bad">{message}</div>
</form></body></html>
"""


def _login_page(next_path: str, message: str = "", status_code: int = 200, **kw) -> HTMLResponse:
    body = LOGIN_PAGE.replace("{next}", html.escape(next_path)).replace(
        "{message}", html.escape(message)
    )
    return HTMLResponse(body, status_code=status_code, **kw)


def _safe_next(text: str) -> str:
    """A path of this server to go to after login; anything else (another site) is /live."""
    if text.startswith("/") and not text.startswith("//") and "\\" not in text:
        return text
    return "/live"


def same_origin(request: Request) -> bool:
    """Whether a state-changing request comes from a page of this server.

    Browsers send Origin with every cross-origin POST; a client that sends neither Origin nor
    Sec-Fetch-Site is not a browser and carries no ambient cookie to abuse.
    """
    origin = request.headers.get("origin")
    if origin is None:
        return request.headers.get("sec-fetch-site") in (None, "same-origin", "none")
    return urlsplit(origin).netloc == request.headers.get("host", "")


async def _form(request: Request) -> dict[str, str]:
    body = b""
    async for chunk in request.stream():
        body += chunk
        if len(body) > FORM_MAX_BYTES:
            raise HTTPException(413, "form too large")
    fields = parse_qs(body.decode("utf-8", "replace"), keep_blank_values=True)
    return {k: v[0] for k, v in fields.items()}


class OperatorAuth:
    """Who the operator of a request is, and the login/logout routes."""

    def __init__(self, db: FleetDB, settings: FleetSettings):
        self.db = db
        self.settings = settings
        self.by_client = FailureLimiter(
            settings.login_failures_per_min, settings.login_failures_burst
        )
        self.by_name = FailureLimiter(
            settings.login_failures_per_min, settings.login_failures_burst
        )
        self._slots: asyncio.Semaphore | None = None
        self.bearer = BEARER

    async def identify(
        self, request: Request, credentials: HTTPAuthorizationCredentials | None = None
    ) -> Operator | None:
        if credentials is None:
            credentials = await self.bearer(request)
        if credentials is not None:
            return await run_in_threadpool(check_token, self.db, credentials.credentials)
        session_id = request.cookies.get(SESSION_COOKIE)
        if session_id:
            return await run_in_threadpool(check_session, self.db, session_id)
        return None

    def dependencies(self):
        """(api_operator, page_operator, admin_operator): FastAPI dependencies."""

        async def api_operator(request: Request, credentials: Credentials) -> Operator:
            operator = await self.identify(request, credentials)
            if operator is None:
                raise HTTPException(
                    401, "operator credential required", headers={"WWW-Authenticate": "Bearer"}
                )
            request.state.operator = operator  # what a route of the query API shows depends on it
            return operator

        async def page_operator(request: Request) -> Operator:
            operator = await self.identify(request)
            if operator is None:
                where = quote(request.url.path, safe="/")
                raise HTTPException(303, "sign in", headers={"Location": f"/login?next={where}"})
            return operator

        async def admin_operator(request: Request, credentials: Credentials) -> Operator:
            operator = await api_operator(request, credentials)
            if not operator.admin:
                raise HTTPException(403, "admin role required")
            return operator

        return api_operator, page_operator, admin_operator

    async def _check_password(self, name: str, password: str) -> Operator | None:
        if self._slots is None:
            self._slots = asyncio.Semaphore(self.settings.auth_hash_concurrency)
        async with self._slots:
            return await run_in_threadpool(check_password, self.db, name, password)

    def router(self) -> APIRouter:
        router = APIRouter(include_in_schema=False)

        @router.get("/login", response_class=HTMLResponse)
        async def login_page(next: str = "/live"):
            return _login_page(_safe_next(next))

        @router.post("/login", response_class=HTMLResponse)
        async def login(request: Request):
            if not same_origin(request):
                raise HTTPException(403, "cross-origin request")
            form = await _form(request)
            name, password = form.get("name", "")[:64], form.get("password", "")
            next_path = _safe_next(form.get("next", "/live"))
            client = request.client.host if request.client else "?"
            if not (self.by_client.allowed(client) and self.by_name.allowed(name)):
                return _login_page(
                    next_path,
                    "too many failed sign-ins; try again in a minute",
                    429,
                    headers={"Retry-After": str(RETRY_AFTER_S)},
                )
            operator = await self._check_password(name, password)
            if operator is None:
                self.by_client.failed(client)
                self.by_name.failed(name)
                log.warning("operator login refused", operator=name, client=client)
                return _login_page(next_path, "wrong operator name or password", 401)
            session_id = await run_in_threadpool(
                open_session, self.db, operator, self.settings.session_ttl_s
            )
            log.info("operator logged in", operator=name, client=client)
            response = RedirectResponse(next_path, status_code=303)
            response.set_cookie(
                SESSION_COOKIE,
                session_id,
                max_age=int(self.settings.session_ttl_s),
                path="/",
                httponly=True,
                samesite="strict",
                secure=request.url.scheme == "https",
            )
            return response

        @router.post("/logout")
        async def logout(request: Request):
            if not same_origin(request):
                raise HTTPException(403, "cross-origin request")
            form = await _form(request)
            session_id = request.cookies.get(SESSION_COOKIE, "")
            operator = await run_in_threadpool(check_session, self.db, session_id)
            if operator is None:
                return RedirectResponse("/login", status_code=303)
            if not hmac.compare_digest(form.get("csrf", ""), operator.csrf):
                raise HTTPException(403, "CSRF token missing or wrong")
            await run_in_threadpool(close_session, self.db, session_id)
            response = RedirectResponse("/login", status_code=303)
            response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
            return response

        return router
