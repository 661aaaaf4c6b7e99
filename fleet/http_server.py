"""How the fleet app is served: uvicorn with deadlines on reading a request's headers.

uvicorn closes an idle keep-alive connection, but a client that sends a request's headers a
byte at a time resets that timer with every byte and holds its connection (and a file
descriptor) for as long as it likes: 500 such connections stayed open for 45 s. Here each
request's headers must be complete within `http_header_timeout_s` of the connection opening
or of the previous response; the body has its own deadline in the ingest handler.
"""

from __future__ import annotations

import asyncio
import ssl

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from gyrogate.fleet.settings import FleetSettings


def header_deadline_protocol(header_timeout_s: float) -> type[H11Protocol]:
    """An h11 protocol class that closes a connection whose request headers are late."""

    class HeaderDeadlineH11Protocol(H11Protocol):
        _header_timer: asyncio.TimerHandle | None = None

        def _arm_header_deadline(self) -> None:
            self._cancel_header_deadline()
            self._header_timer = self.loop.call_later(header_timeout_s, self._headers_late)

        def _cancel_header_deadline(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _in_request(self) -> bool:
            return self.cycle is not None and not self.cycle.response_complete

        def connection_made(self, transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm_header_deadline()

        def handle_events(self) -> None:
            super().handle_events()
            if self._in_request():  # the headers are in: the handler owns the deadlines now
                self._cancel_header_deadline()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing() and not self._in_request():
                self._arm_header_deadline()  # the next request on this connection

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_header_deadline()
            super().connection_lost(exc)

        def _headers_late(self) -> None:
            self._header_timer = None
            if not self._in_request() and not self.transport.is_closing():
                self.transport.close()

    return HeaderDeadlineH11Protocol


def check_tls_files(settings: FleetSettings) -> str | None:
    """Why the HTTPS certificate and key cannot be used (None: they can, or no TLS)."""
    cert, key = settings.http_tls_cert, settings.http_tls_key
    if not cert and not key:
        return None
    if not (cert and key):
        return "http_tls_cert and http_tls_key go together"
    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as exc:
        return f"https certificate {cert} / key {key}: {exc}"
    return None


def server_config(app, settings: FleetSettings, **kwargs) -> uvicorn.Config:
    """The uvicorn configuration of the fleet HTTP server (serve and the tests use it):
    HTTPS when settings.http_tls_cert is set. uvicorn reads the files once, at start; a
    renewed certificate takes a restart of the server."""
    if settings.http_tls_cert:
        kwargs.update(ssl_certfile=settings.http_tls_cert, ssl_keyfile=settings.http_tls_key)
    return uvicorn.Config(
        app,
        http=header_deadline_protocol(settings.http_header_timeout_s),
        log_level="warning",
        access_log=False,
        **kwargs,
    )
