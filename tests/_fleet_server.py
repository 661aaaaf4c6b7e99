"""The fleet HTTP app served by a real uvicorn on a free port, in a thread."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Iterator

import uvicorn

from gyrogate.fleet.app import create_app
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.http_server import server_config
from gyrogate.fleet.settings import FleetSettings


@contextlib.contextmanager
def running_server(db: FleetDB, settings: FleetSettings | None = None) -> Iterator[str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = settings or FleetSettings()
    # The server configuration `fleet serve` uses (header deadlines included).
    config = server_config(create_app(db, settings), settings, host="127.0.0.1", port=port)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        if time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"{'https' if settings.http_tls_cert else 'http'}://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)


def operator_headers(db: FleetDB, name: str = "ops", role: str = "read-only") -> dict[str, str]:
    """Authorization headers of a new operator's API token (the query API needs one)."""
    from gyrogate.fleet.operators import add_operator, add_token

    add_operator(db, name, "correct horse battery staple", role)
    return {"Authorization": f"Bearer {add_token(db, name)}"}


def read_events_from(lines, n):
    """The next n server-sent events (event name and JSON data) of a stream's lines."""
    events, event = [], {}
    for line in lines:
        if line.startswith("event: "):
            event["event"] = line[7:]
        elif line.startswith("data: "):
            event["data"] = json.loads(line[6:])
        elif line == "" and event:
            events.append(event)
            event = {}
            if len(events) == n:
                return events
    raise AssertionError(f"stream ended after {events}")
