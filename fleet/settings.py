"""Settings of the fleet server: its own configuration file, or command-line flags.

The fleet server's file (`/etc/gyrogate-fleet/fleet.toml`, `gyrogate fleet config example`)
holds the keys of FleetSettings at its top level and nothing else: an unknown key is an error
with its name. A file whose keys sit in a `[fleet]` table, as in the gateway's configuration
format the server used to read, still loads, with a deprecation warning; its other tables
(the car's) are ignored, as they always were.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from gyrogate.settings import checked_by, setting


def _db_url_problem(value: str) -> str | None:
    # sqlalchemy is imported only when a [fleet] table is loaded, not by every command.
    from gyrogate.storage.engine import database_url_problem

    return database_url_problem(value)


def tile_url_problem(value: str) -> str | None:
    """Why `value` is no usable tile URL template (http(s), {z}, {x} and {y}), or None."""
    parts = urlsplit(value)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return f"an http:// or https:// URL, got {value!r}"
    if "{" in parts.netloc or "}" in parts.netloc:
        return "the host may hold no placeholder (the page's Content-Security-Policy names it)"
    missing = [p for p in ("{z}", "{x}", "{y}") if p not in value]
    if missing:
        return f"needs {', '.join(missing)}"
    return None


def tile_origin(url: str) -> str:
    """scheme://host[:port] of a tile URL template, for the Content-Security-Policy."""
    parts = urlsplit(url)
    return f"{parts.scheme}://{parts.netloc}"


@dataclass(frozen=True)
class FleetSettings:
    db_url: str = setting(
        "fleet.db",
        doc="database: postgresql+psycopg://user@host/db, or a SQLite file path (embedded)",
        check=checked_by(_db_url_problem),
    )
    pg_schema: str = setting("", doc="PostgreSQL schema to use; empty: the server's default")
    mqtt: str = setting(
        "127.0.0.1:1883", doc="broker HOST:PORT (any node of a cluster); empty: no MQTT ingest"
    )
    mqtt_username: str = setting("", doc="broker user; empty: anonymous")
    mqtt_password: str = setting(
        "",
        doc="broker password as a secret spec (file:/path or credential:NAME); empty: none",
        secret=True,
    )
    mqtt_ca_file: str = setting("", doc="CA file: connect with TLS when set")
    group: str = setting("gyrogate-fleet", doc="shared-subscription group of the workers")
    topic_prefix: str = setting("gyrogate/v1", doc="topics: <prefix>/<vehicle>/heading")
    client_id: str = setting(
        "",
        doc="MQTT client id prefix; empty: <group>-<hostname>. Worker i of serve adds -i. "
        "Keep it stable: the broker keeps a worker's unacknowledged and queued messages in "
        "its session for that id; after a change of prefix or worker count serve drains the "
        "sessions it no longer uses (fleet drain-session for workers run outside serve)",
    )
    session_expiry_s: int = setting(
        86400, unit="s", doc="MQTT v5 session expiry of a worker (0: no persistent session)"
    )
    drain_idle_s: float = setting(
        2.0,
        unit="s",
        doc="draining a session no worker uses any more: it is empty once nothing has come "
        "for this long after it left the group",
        min=0.1,
    )
    keepalive_s: int = setting(30, unit="s", doc="MQTT keep-alive", min=5, max=65535)
    # mosquitto walks a client's in-flight list on every PUBACK: a few hundred keeps that
    # cheap and is still far more than one commit's worth at thousands of messages/s.
    receive_maximum: int = setting(
        500, doc="unacknowledged messages the broker may have in flight to a worker", min=1
    )
    batch_max_records: int = setting(
        2000, doc="records written in one transaction at most", min=1, max=100_000
    )
    batch_max_wait_s: float = setting(
        0.01,
        unit="s",
        doc="longest a received record waits for its batch to fill",
        min=0.0,
    )
    auto_register: bool = setting(
        False,
        doc="register an unknown (valid) vehicle id on its first MQTT message instead of "
        "rejecting it as unknown_vehicle; for small closed fleets only: anyone who may "
        "publish on the broker can then add vehicles",
    )
    http: str = setting("127.0.0.1:8080", doc="HTTP HOST:PORT (ingest, query API, live page)")
    http_header_timeout_s: float = setting(
        10.0,
        unit="s",
        doc="a request's headers must be complete this long after the connection opened "
        "(or the previous response); later, the connection is closed",
        min=0.1,
    )
    http_body_timeout_s: float = setting(
        30.0,
        unit="s",
        doc="longest the reading of an ingest request's body may take (408)",
        min=0.1,
    )
    auth_hash_concurrency: int = setting(
        2, doc="token checks that hash (scrypt, ~50 ms of a core each) at the same time", min=1
    )
    auth_queue_max: int = setting(
        32, doc="token checks waiting for a hashing slot; beyond, the answer is 429", min=0
    )
    auth_failures_per_min: float = setting(
        30.0,
        doc="refused tokens a client address may send a minute before it gets 429 without a "
        "check (a burst of auth_failures_burst is allowed)",
        min=0.1,
    )
    auth_failures_burst: int = setting(10, doc="refused tokens a client may send at once", min=1)
    session_ttl_s: float = setting(
        43200.0,
        unit="s",
        doc="an operator's login session of the live page lasts this long",
        min=60.0,
    )
    login_failures_per_min: float = setting(
        6.0,
        doc="refused operator logins a client address (and, separately, an operator name) may "
        "have a minute before logins get 429 without a check (burst login_failures_burst)",
        min=0.1,
    )
    login_failures_burst: int = setting(5, doc="refused logins allowed at once", min=1)
    http_tls_cert: str = setting(
        "", doc="certificate chain file (PEM): serve HTTPS instead of HTTP when set"
    )
    http_tls_key: str = setting("", doc="private key file (PEM) of http_tls_cert")
    workers: int = setting(1, doc="MQTT ingest worker processes on this machine", min=0)
    retention_days: float = setting(
        90.0, unit="days", doc="records older than this are deleted (0: kept)", min=0.0
    )
    edr_retention_days: float = setting(
        365.0,
        unit="days",
        doc="EDR windows triggered longer ago than this are deleted, complete or not, "
        "with their chunks and blocks (0: kept)",
        min=0.0,
    )
    retention_interval_s: float = setting(
        3600.0, unit="s", doc="time between retention passes", min=1.0
    )
    max_payload_bytes: int = setting(
        512 * 1024, unit="bytes", doc="largest accepted batch", min=1024
    )
    max_records: int = setting(1000, doc="most records in one batch", min=1)
    max_future_s: float = setting(
        600.0, unit="s", doc="how far a record's time may lie ahead of the server clock"
    )
    reject_log_interval_s: float = setting(
        60.0, unit="s", doc="one log line per reject reason and vehicle per interval"
    )
    reject_flush_s: float = setting(
        5.0, unit="s", doc="how often reject counts are added to the rejects table", min=0.05
    )
    live_poll_s: float = setting(
        0.5, unit="s", doc="how often the live stream looks for new states", min=0.05
    )
    tile_url: str = setting(
        "https://tile.openstreetmap.org/{z}/{x}/{y}.png",
        doc="map tiles of the live page: an http(s) URL with {z}, {x} and {y}; the browser "
        "loads them, the page's Content-Security-Policy allows this origin only. "
        "OpenStreetMap's server is for light use (its tile usage policy): run your own for a fleet",
        check=checked_by(tile_url_problem),
    )
    tile_attribution: str = setting(
        "\u00a9 OpenStreetMap contributors",
        doc="attribution shown on the map (plain text), as the tile provider requires",
    )
    trail_s: float = setting(
        600.0,
        unit="s",
        doc="how much of each vehicle's track the live page draws, up to its newest record "
        "(also the span of a vehicle's page; 0: no trails)",
        min=0.0,
        max=86400.0,
    )


def load_fleet_config(path: str | Path) -> tuple[FleetSettings, str | None]:
    """The settings of a fleet configuration file and a deprecation warning (None: none).

    Raises ConfigError naming the file and every bad key.
    """
    from gyrogate.settings import ConfigError, load_settings

    path = Path(path)
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError([f"{path}: no such file"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{path}: {exc}"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{path}: not valid TOML ({exc})"]) from None
    warning = None
    if isinstance(table.get("fleet"), dict):
        warning = (
            f"{path}: a [fleet] table (the gateway's configuration format) is deprecated;"
            " put its keys at the top level of the fleet server's own file"
            " (gyrogate fleet config example)"
        )
        table = table["fleet"]
    try:
        return load_settings(FleetSettings, table), warning
    except ConfigError as exc:
        raise ConfigError([f"{path}: {e}" for e in exc.errors]) from None


def example_fleet_toml() -> str:
    """Every key of the fleet server's configuration at its default, documented."""
    import json

    from gyrogate.settings import describe

    lines = [
        "# gyrogate fleet server configuration: every key with its default. Units are in the",
        "# comments. Check a file with `gyrogate fleet config check FILE`.",
        "",
    ]
    for key, default, unit, doc in describe(FleetSettings):
        lines.append(f"# {doc}" + (f" [{unit}]" if unit else ""))
        # JSON's strings, numbers and booleans are valid TOML for these values.
        lines.append(f"{key} = {json.dumps(default, ensure_ascii=False)}")
    return "\n".join(lines) + "\n"
