"""The fleet service: MQTT ingest worker processes, the HTTP server, retention.

`run_worker` is one ingest worker in the foreground (what `gyrogate fleet worker` runs, one
per systemd unit when workers are spread over machines). `serve` runs the HTTP server in this
process and supervises `settings.workers` worker processes, restarting a dead one under its
own client id so the broker hands its unacknowledged messages back.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import socket
import threading
import time
from dataclasses import replace
from typing import Any

from sqlalchemy import exc as sa_exc
from sqlalchemy.engine import make_url

from gyrogate.errors import UsageError
from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.edr import EdrFleetStore
from gyrogate.fleet.mqtt_ingest import MqttIngestWorker, default_client_id, parse_hostport
from gyrogate.fleet.settings import FleetSettings
from gyrogate.log import configure_logging, get_logger

log = get_logger("gyrogate.fleet.service")
RESTART_DELAY_S = 1.0
DB_URL_FORMS = "use postgresql+psycopg://user@host/db or a SQLite file path"


def open_db(settings: FleetSettings) -> FleetDB:
    """FleetDB.open, with every start-up failure as one UsageError line (exit 2)."""
    where = _safe_url(settings.db_url)
    if settings.pg_schema:
        where += f" (schema {settings.pg_schema})"
    scheme = settings.db_url.partition("://")[0] if "://" in settings.db_url else "sqlite"
    if scheme.partition("+")[0] not in ("postgresql", "sqlite"):
        raise UsageError(f"database {where}: unsupported URL; {DB_URL_FORMS}")
    try:
        return FleetDB.open(settings.db_url, pg_schema=settings.pg_schema or None)
    except sa_exc.NoSuchModuleError:
        raise UsageError(f"database {where}: unsupported URL; {DB_URL_FORMS}") from None
    except sa_exc.ArgumentError as exc:
        raise UsageError(f"database {where}: {_first_line(exc)}") from None
    except sa_exc.OperationalError as exc:
        raise UsageError(f"database {where} unavailable: {_first_line(exc)}") from None
    except sa_exc.ProgrammingError as exc:
        # e.g. a pg_schema that does not exist: there is nowhere to create the tables.
        hint = f" (does schema {settings.pg_schema} exist?)" if settings.pg_schema else ""
        raise UsageError(f"database {where}: {_first_line(exc)}{hint}") from None
    except ValueError as exc:  # make_engine: an unsupported URL or a bad schema name
        raise UsageError(f"database {where}: {exc}") from None


def _safe_url(text: str) -> str:
    """A database URL for a message: without its password."""
    if "://" not in text:
        return text
    try:
        return make_url(text).render_as_string(hide_password=True)
    except sa_exc.ArgumentError:
        return text.split("://", 1)[0] + "://..."


def _first_line(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None) or exc
    lines = str(orig).strip().splitlines()
    return lines[0][:300] if lines else type(orig).__name__


def bind_http(address: str) -> socket.socket:
    """A listening socket on HOST:PORT; a UsageError (exit 2) when it cannot be had."""
    host, port = parse_hostport(address, 8080)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        raise UsageError(f"http {address}: {exc}") from None
    family, _, _, _, sockaddr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(sockaddr)
        sock.listen(2048)
    except OSError as exc:
        sock.close()
        raise UsageError(f"http {address}: cannot listen: {exc.strerror or exc}") from None
    return sock


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(_signum, _frame) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def with_broker_secret(settings: FleetSettings) -> FleetSettings:
    """fleet.mqtt_password is a secret spec: resolved once, in the process that connects."""
    from gyrogate.secrets import resolve_spec

    return replace(
        settings, mqtt_password=resolve_spec("fleet.mqtt_password", settings.mqtt_password)
    )


def run_worker(
    settings: FleetSettings,
    client_id: str,
    stop: threading.Event | None = None,
    ready: Any = None,
    *,
    commit_log: str | None = None,
) -> int:
    """One MQTT ingest worker until SIGTERM/SIGINT (or `stop`); returns an exit code.

    ready: an Event (threading or multiprocessing) set once the worker is subscribed.
    commit_log: a file the worker logs each commit to (bench instrumentation, see
    MqttIngestWorker).
    """
    settings = with_broker_secret(settings)
    stop = stop or threading.Event()
    parse_mqtt_address(settings.mqtt)
    db = open_db(settings)
    if threading.current_thread() is threading.main_thread():
        _stop_on_signals(stop)
    worker = MqttIngestWorker(db, settings, client_id, commit_log=commit_log)
    worker.start()
    try:
        while not stop.wait(0.2):
            if worker.failed.is_set():
                return 70  # restarted by the supervisor or systemd
            if ready is not None and worker.subscribed.is_set():
                ready.set()
    finally:
        worker.stop()
        db.close()
        log.info("worker stopped", client_id=client_id, **vars(worker.stats))
    return 0


def _worker_main(settings: FleetSettings, client_id: str, log_level: str, ready) -> None:
    configure_logging(log_level)
    raise SystemExit(run_worker(settings, client_id, ready=ready))


class Supervisor:
    """Keeps `settings.workers` worker processes alive, each under a fixed client id.

    The ids (`<prefix>-0` .. `<prefix>-<N-1>`) are recorded in the database per group. A
    start with fewer workers or another prefix finds the ids of the last start that are no
    longer used and drains their persistent sessions (drain_session): otherwise the broker
    would keep queueing a share of every message for them, messages it already acknowledged
    to the gateways and no worker would ever read.
    """

    def __init__(self, settings: FleetSettings, log_level: str = "info", db: FleetDB | None = None):
        self.settings = settings
        self.log_level = log_level
        self.db = db
        prefix = default_client_id(settings)
        self.client_ids = [f"{prefix}-{i}" for i in range(settings.workers)]
        self._ctx = mp.get_context("spawn")
        # Set by each worker once subscribed: a drain may take the old sessions out of the
        # group only then, or the group would have no member and the broker would drop
        # (after acknowledging them) what is published meanwhile.
        self.ready = {cid: self._ctx.Event() for cid in self.client_ids}
        self.processes: dict[str, mp.process.BaseProcess] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="fleet-supervisor", daemon=True)
        self._drainer: threading.Thread | None = None

    def _spawn(self, client_id: str) -> None:
        p = self._ctx.Process(
            target=_worker_main,
            args=(self.settings, client_id, self.log_level, self.ready[client_id]),
            name=f"fleet-worker-{client_id}",
        )
        p.start()
        self.processes[client_id] = p

    def start(self) -> None:
        stale: list[str] = []
        if self.db is not None:
            stale = self.db.claim_sessions(
                self.settings.group, socket.gethostname(), self.client_ids
            )
        for cid in self.client_ids:
            self._spawn(cid)
        self._thread.start()
        if stale:
            log.warning("sessions no longer used; draining them", client_ids=stale)
            self._drainer = threading.Thread(
                target=self._drain_all, args=(stale,), name="fleet-drain", daemon=True
            )
            self._drainer.start()

    def _drain_all(self, client_ids: list[str]) -> None:
        for event in self.ready.values():
            while not event.wait(0.5):
                if self._stop.is_set():
                    return
        for cid in client_ids:
            if self._stop.is_set():
                return
            drain_session(self.settings, self.db, cid, self._stop)

    def _watch(self) -> None:
        while not self._stop.wait(RESTART_DELAY_S):
            for cid, p in list(self.processes.items()):
                if not p.is_alive() and not self._stop.is_set():
                    log.error("worker died; restarting", client_id=cid, exitcode=p.exitcode)
                    self._spawn(cid)

    def stop(self, timeout_s: float = 15.0) -> None:
        self._stop.set()
        for p in self.processes.values():
            if p.is_alive():
                p.terminate()  # SIGTERM: commit, ack, disconnect
        deadline = time.monotonic() + timeout_s
        for p in self.processes.values():
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
        if self._drainer is not None:
            self._drainer.join(max(0.0, deadline - time.monotonic()))


def drain_session(
    settings: FleetSettings, db: FleetDB, client_id: str, stop: threading.Event
) -> bool:
    """Store what the broker holds in `client_id`'s session, then close the session and
    forget the id; False when stopped first (the id stays recorded for the next start)."""
    worker = MqttIngestWorker(db, with_broker_secret(settings), client_id, drain=True)
    if not worker.drain(settings.drain_idle_s, stop):
        return False
    db.forget_session(client_id)
    return True


def retention_pass(
    db: FleetDB, records_days: float, edr_days: float, *, now_s: float | None = None
) -> dict[str, int]:
    """One pass: the records older than records_days, the EDR windows older than edr_days
    (fleet.edr; 0 keeps either). The rows deleted: records, edr_windows, edr_chunks, ..."""
    out = {"records": 0}
    if records_days > 0:
        out["records"] = db.retention(records_days * 86400.0, now_s=now_s)
    edr = {"windows": 0, "chunks": 0, "blocks": 0, "gaps": 0}
    if edr_days > 0:
        edr = EdrFleetStore(db.engine).retention(edr_days * 86400.0, now_s=now_s)
    out.update({f"edr_{k}": v for k, v in edr.items()})
    return out


def _retention_loop(settings: FleetSettings, db: FleetDB, stop: threading.Event) -> None:
    while not stop.wait(settings.retention_interval_s):
        try:
            deleted = retention_pass(db, settings.retention_days, settings.edr_retention_days)
            if any(deleted.values()):
                log.info("retention deleted old rows", **deleted)
        except Exception as exc:
            log.error("retention pass failed", error=repr(exc))


def serve(settings: FleetSettings, log_level: str = "info") -> int:
    """HTTP server + supervised MQTT workers + retention, until SIGTERM/SIGINT.

    Everything that can fail at start (the database, the HTTP port) is tried before any
    worker starts, and fails with one UsageError line (exit 2).
    """
    if settings.mqtt:
        parse_mqtt_address(settings.mqtt)
    if settings.http:
        from gyrogate.fleet.http_server import check_tls_files

        problem = check_tls_files(settings)
        if problem:
            raise UsageError(problem)
    db = open_db(settings)
    try:
        sock = bind_http(settings.http) if settings.http else None
    except UsageError:
        db.close()
        raise
    stop = threading.Event()
    supervisor = None
    if settings.mqtt and settings.workers > 0:
        supervisor = Supervisor(settings, log_level, db)
        supervisor.start()
    if settings.retention_days > 0 or settings.edr_retention_days > 0:
        threading.Thread(
            target=_retention_loop, args=(settings, db, stop), daemon=True, name="retention"
        ).start()
    # Our handlers first: uvicorn puts back the previous handlers after its graceful shutdown
    # and re-raises the signal, which then only sets `stop` and the workers are stopped below.
    _stop_on_signals(stop)
    try:
        if settings.http:
            import uvicorn

            from gyrogate.fleet.app import create_app
            from gyrogate.fleet.http_server import server_config

            host, port = sock.getsockname()[:2]
            server = uvicorn.Server(server_config(create_app(db, settings), settings))
            scheme = "https" if settings.http_tls_cert else "http"
            log.info("http listening", host=host, port=port, scheme=scheme)
            server.run(sockets=[sock])
        else:
            while not stop.wait(1.0):
                pass
    finally:
        stop.set()
        if supervisor is not None:
            supervisor.stop()
        if sock is not None:
            sock.close()
        db.close()
    return 0


def parse_mqtt_address(address: str) -> tuple[str, int]:
    """HOST:PORT of the broker, or a UsageError naming what is wrong."""
    try:
        host, port = parse_hostport(address, 1883)
    except ValueError:
        raise UsageError(f"mqtt {address!r}: not HOST:PORT") from None
    if not host or not 0 < port < 65536:
        raise UsageError(f"mqtt {address!r}: not HOST:PORT")
    return host, port


def with_overrides(settings: FleetSettings, **overrides) -> FleetSettings:
    """The settings with the given (non-None) fields replaced."""
    return replace(settings, **{k: v for k, v in overrides.items() if v is not None})
