"""Who may do what on the broker: mosquitto's password file and ACL file, from the database.

The broker, not the topic name, decides who a vehicle is. Every vehicle has a broker account
named by its id, whose password is its token (`gyrogate fleet add-vehicle`); the ACL lets it
publish only under `<prefix>/<id>/` (records, its retained status and its last will) and read
only its own command topics `<prefix>/<id>/cmd/#`. Ingest workers have accounts of their own
(`gyrogate fleet add-worker`) that may read every vehicle's records, statuses, driving events
and event data recorder windows (`<prefix>/+/edr`), through the shared subscription; the
fleet server's command client (fleet/commands.py) logs in with the same account, so a
worker may also publish every vehicle's commands `<prefix>/+/cmd/#` and read every vehicle's
acknowledgements `<prefix>/+/ack` (the ingest workers send the `edr_ack` of a window they
stored whole), and publish nothing else. A vehicle's own
`<prefix>/<id>/edr` falls under its `<prefix>/<id>/#`: no car may publish another's window.
Anonymous access is off.

The database keeps only the hashes, in mosquitto's own `$7$` format (PBKDF2-SHA512, what
`mosquitto_passwd` writes), so `write_broker_config` can regenerate the files at any time
without knowing a single password. mosquitto 2.0 reads the password and ACL files again on
SIGHUP: regenerate, then `systemctl reload mosquitto` (or `kill -HUP`).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import re
import secrets
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import select

from gyrogate.errors import GyrogateError
from gyrogate.fleet.db import FleetDB, broker_accounts
from gyrogate.vehicle_id import vehicle_id_problem

# The secrets are 256-bit random tokens, not passwords a person chose: no iteration count
# makes them easier or harder to guess, and mosquitto pays it on every connect.
PBKDF2_ITERATIONS = 1000
SALT_BYTES = 12  # what mosquitto_passwd uses
ROLES = ("vehicle", "worker")
# A topic prefix goes into ACL lines verbatim: no wildcards, no line breaks, no spaces.
_PREFIX_RE = re.compile(r"[A-Za-z0-9._-]+(/[A-Za-z0-9._-]+)*")
FILE_MODE = 0o640  # the broker's group reads them; nobody else


class AccountExists(GyrogateError, ValueError):
    """An account of another role holds the name, or a worker account exists already."""


def mosquitto_hash(password: str, *, salt: bytes | None = None) -> str:
    """`$7$<iterations>$<salt>$<hash>`: a password-file hash mosquitto 2.0 verifies."""
    salt = salt if salt is not None else secrets.token_bytes(SALT_BYTES)
    digest = hashlib.pbkdf2_hmac("sha512", password.encode(), salt, PBKDF2_ITERATIONS)
    b64 = base64.b64encode
    return f"$7${PBKDF2_ITERATIONS}${b64(salt).decode()}${b64(digest).decode()}"


def mosquitto_verify(password: str, stored: str) -> bool:
    """Whether `password` matches a `$7$` hash (for tests and checks; mosquitto does its own)."""
    parts = stored.split("$")
    if len(parts) != 5 or parts[1] != "7":
        return False
    salt, expected = base64.b64decode(parts[3]), base64.b64decode(parts[4])
    digest = hashlib.pbkdf2_hmac("sha512", password.encode(), salt, int(parts[2]))
    return hmac.compare_digest(digest, expected)


def _check_name(name: str) -> None:
    # Account names go into the password file (`name:hash`) and ACL lines (`user name`): the
    # vehicle-id rule keeps out ':', spaces, line breaks and topic wildcards.
    problem = vehicle_id_problem(name)
    if problem is not None:
        raise ValueError(problem.replace("vehicle id", "broker account name"))


def set_account(db: FleetDB, username: str, role: str, password: str) -> None:
    """Create or replace the broker account `username` (a vehicle's id or a worker's name).

    A name belongs to one role: a worker may not take a vehicle's name, nor the reverse (the
    ACL would give it the other's rights).
    """
    if role not in ROLES:
        raise ValueError(f"role {role!r}: one of {', '.join(ROLES)}")
    _check_name(username)
    with db.engine.connect() as conn:
        row = conn.execute(
            select(broker_accounts.c.role).where(broker_accounts.c.username == username)
        ).first()
    if row is not None and row.role != role:
        raise AccountExists(f"broker account {username} exists already as a {row.role}")
    values = {
        "username": username,
        "role": role,
        "password_hash": mosquitto_hash(password),
        "created_at": datetime.fromtimestamp(time.time(), tz=UTC),
    }
    stmt = db._insert(broker_accounts).values(values)
    stmt = stmt.on_conflict_do_update(
        index_elements=["username"], set_={"password_hash": values["password_hash"]}
    )
    with db._writer.begin() as conn:
        conn.execute(stmt)


def add_worker(db: FleetDB, name: str, *, rotate: bool = False) -> str:
    """A new broker account for ingest workers; returns its password (shown only once)."""
    _check_name(name)
    if not rotate and any(a.username == name for a in accounts(db)):
        raise AccountExists(f"broker account {name} exists already (rotate its password?)")
    password = secrets.token_urlsafe(32)
    set_account(db, name, "worker", password)
    return password


@dataclass(frozen=True)
class Account:
    username: str
    role: str
    password_hash: str


def accounts(db: FleetDB) -> list[Account]:
    with db.engine.connect() as conn:
        rows = conn.execute(
            select(
                broker_accounts.c.username,
                broker_accounts.c.role,
                broker_accounts.c.password_hash,
            ).order_by(broker_accounts.c.username)
        )
        return [Account(r.username, r.role, r.password_hash) for r in rows]


def acl_text(accts: list[Account], topic_prefix: str) -> str:
    """The mosquitto ACL file: each vehicle its own topics; workers read all vehicles'
    records, statuses and acknowledgements and write their commands."""
    if not _PREFIX_RE.fullmatch(topic_prefix):
        raise ValueError(f"topic prefix {topic_prefix!r}: levels of letters, digits, . _ -")
    lines = [
        "# mosquitto ACL of the gyrogate fleet, written by `gyrogate fleet broker-config`.",
        "# Anything not allowed here is denied. Reload the broker after a change (SIGHUP).",
        "",
    ]
    for a in accts:
        lines.append(f"user {a.username}")
        if a.role == "worker":
            # The shared subscription $share/<group>/<prefix>/+/heading is checked against
            # its topic filter without the $share/<group>/ part.
            lines.append(f"topic read {topic_prefix}/+/heading")
            lines.append(f"topic read {topic_prefix}/+/status")
            # driving events and the event data recorder's windows (fleet/edr.py)
            lines.append(f"topic read {topic_prefix}/+/event")
            lines.append(f"topic read {topic_prefix}/+/edr")
            # fleet/commands.py: commands out (retained, cleared once answered), answers in
            lines.append(f"topic write {topic_prefix}/+/cmd/#")
            lines.append(f"topic read {topic_prefix}/+/ack")
        else:
            lines.append(f"topic write {topic_prefix}/{a.username}/#")
            lines.append(f"topic read {topic_prefix}/{a.username}/cmd/#")
        lines.append("")
    return "\n".join(lines)


def password_text(accts: list[Account]) -> str:
    return "".join(f"{a.username}:{a.password_hash}\n" for a in accts)


@dataclass(frozen=True)
class Listener:
    """A broker listener of the configuration: HOST:PORT, with TLS when cert and key are set."""

    host: str
    port: int
    tls_cert: str = ""
    tls_key: str = ""


def config_text(out_dir: Path, listeners: list[Listener]) -> str:
    lines = [
        "# gyrogate fleet: broker authentication and authorisation, written by",
        "# `gyrogate fleet broker-config`. Include it from mosquitto.conf:",
        f"#     include_dir {out_dir}",
        "# After adding vehicles or workers, run broker-config again and reload the broker:",
        "#     systemctl reload mosquitto     (or: kill -HUP <pid of mosquitto>)",
        "# A new listener or certificate needs a restart (mosquitto 2.0 reads them at start).",
        "allow_anonymous false",
        f"password_file {out_dir / 'passwd'}",
        f"acl_file {out_dir / 'acl'}",
    ]
    for ln in listeners:
        lines += ["", f"listener {ln.port} {ln.host}" if ln.host else f"listener {ln.port}"]
        if ln.tls_cert:
            lines += [f"certfile {ln.tls_cert}", f"keyfile {ln.tls_key}", "tls_version tlsv1.2"]
    return "\n".join(lines) + "\n"


def write_private(path: Path, text: str, mode: int = FILE_MODE) -> None:
    """Replace `path` atomically with a file of `mode` (never briefly wider)."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)  # O_CREAT's mode is narrowed by the umask, never widened
        os.write(fd, text.encode())
    finally:
        os.close(fd)
    os.replace(tmp, path)


def write_broker_config(
    db: FleetDB, out_dir: Path, topic_prefix: str, listeners: list[Listener]
) -> list[Path]:
    """Write gyrogate.conf, passwd and acl into `out_dir`; returns their paths."""
    out_dir = out_dir.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    accts = accounts(db)
    files = {
        "passwd": password_text(accts),
        "acl": acl_text(accts, topic_prefix),
        "gyrogate.conf": config_text(out_dir, listeners),
    }
    written = []
    for name, text in files.items():
        write_private(out_dir / name, text)
        written.append(out_dir / name)
    return written


def add_vehicle(db: FleetDB, vehicle: str, *, rotate: bool = False) -> str:
    """Register a vehicle (FleetDB.add_vehicle) and give it a broker account whose password
    is the same token: one secret for both uplinks. Returns the token (shown only once)."""
    _check_name(vehicle)
    if any(a.username == vehicle and a.role != "vehicle" for a in accounts(db)):
        raise AccountExists(f"broker account {vehicle} exists already as a worker")
    token = db.add_vehicle(vehicle, rotate=rotate)
    set_account(db, vehicle, "vehicle", token)
    return token
