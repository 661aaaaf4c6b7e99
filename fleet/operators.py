"""Operators: the people (and scripts) who may read the query API, the stream and the live page.

- Accounts (`gyrogate fleet add-operator NAME`): a password hashed with argon2id, and a role:
  `read-only` reads everything an operator may see, `admin` also the operator accounts.
- API tokens (`gyrogate fleet add-operator-token NAME`): `gyo.<id>.<secret>`, a bearer token
  shown once. The secret is 256 random bits, so a SHA-256 of it is all that is stored (a slow
  hash protects guessable passwords; nobody guesses 256 bits).
- Sessions of the live page: a random session id in an HttpOnly cookie, stored as its
  SHA-256 with the operator, an expiry and the session's CSRF token. Sessions live in the
  database like everything else, so any number of servers behind a load balancer share them.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from dataclasses import dataclass
from datetime import UTC, datetime

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import delete, func, select

from gyrogate.errors import GyrogateError
from gyrogate.fleet.db import FleetDB, operator_sessions, operator_tokens, operators
from gyrogate.vehicle_id import vehicle_id_problem

ROLES = ("read-only", "admin")
TOKEN_PREFIX = "gyo"
PASSWORD_MIN_LEN = 10
_hasher = PasswordHasher()
# Verified against when the name is unknown, so an unknown name costs what a known one does
# and the time of a refusal does not tell which names exist.
_DUMMY_HASH = _hasher.hash(secrets.token_urlsafe(16))


class OperatorExists(GyrogateError, ValueError):
    """add_operator of an existing name without rotate=True."""


class UnknownOperator(GyrogateError, ValueError):
    """A token for an operator that does not exist."""


@dataclass(frozen=True)
class Operator:
    name: str
    role: str
    csrf: str = ""  # the session's CSRF token; empty for a bearer token

    @property
    def admin(self) -> bool:
        return self.role == "admin"


def _now() -> datetime:
    return datetime.fromtimestamp(time.time(), tz=UTC)


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def add_operator(
    db: FleetDB, name: str, password: str, role: str = "read-only", *, rotate: bool = False
) -> None:
    """Create an operator account (or, with rotate, replace its password and role)."""
    problem = vehicle_id_problem(name)  # the same rule keeps names printable and short
    if problem is not None:
        raise ValueError(problem.replace("vehicle id", "operator name"))
    if role not in ROLES:
        raise ValueError(f"role {role!r}: one of {', '.join(ROLES)}")
    if len(password) < PASSWORD_MIN_LEN:
        raise ValueError(f"a password has at least {PASSWORD_MIN_LEN} characters")
    with db.engine.connect() as conn:
        exists = conn.execute(select(operators.c.name).where(operators.c.name == name)).first()
    if exists is not None and not rotate:
        raise OperatorExists(f"operator {name} exists already (--rotate to replace)")
    values = {
        "name": name,
        "role": role,
        "password_hash": _hasher.hash(password),
        "created_at": _now(),
    }
    stmt = db._insert(operators).values(values)
    stmt = stmt.on_conflict_do_update(
        index_elements=["name"], set_={"password_hash": values["password_hash"], "role": role}
    )
    with db._writer.begin() as conn:
        conn.execute(stmt)
        if exists is not None:  # a new password ends the sessions opened with the old one
            conn.execute(delete(operator_sessions).where(operator_sessions.c.operator == name))


def check_password(db: FleetDB, name: str, password: str) -> Operator | None:
    """The operator when `password` is theirs, else None (argon2: tens of ms of a core)."""
    with db.engine.connect() as conn:
        row = conn.execute(
            select(operators.c.role, operators.c.password_hash).where(operators.c.name == name)
        ).first()
    try:
        _hasher.verify(row.password_hash if row is not None else _DUMMY_HASH, password)
    except (VerificationError, InvalidHashError):
        return None
    return Operator(name, row.role) if row is not None else None


def add_token(db: FleetDB, name: str) -> str:
    """A new API bearer token of operator `name`, returned once."""
    with db.engine.connect() as conn:
        if conn.execute(select(operators.c.name).where(operators.c.name == name)).first() is None:
            raise UnknownOperator(f"no operator {name} (add-operator first)")
    token_id, secret = secrets.token_hex(8), secrets.token_urlsafe(32)
    with db._writer.begin() as conn:
        conn.execute(
            operator_tokens.insert().values(
                id=token_id, operator=name, token_hash=_sha256(secret), created_at=_now()
            )
        )
    return f"{TOKEN_PREFIX}.{token_id}.{secret}"


def check_token(db: FleetDB, token: str) -> Operator | None:
    prefix, _, rest = token.partition(".")
    token_id, _, secret = rest.partition(".")
    if prefix != TOKEN_PREFIX or not token_id or not 0 < len(secret) <= 128:
        return None
    with db.engine.connect() as conn:
        row = conn.execute(
            select(operator_tokens.c.token_hash, operators.c.name, operators.c.role)
            .join(operators, operators.c.name == operator_tokens.c.operator)
            .where(operator_tokens.c.id == token_id)
        ).first()
    if row is None or not hmac.compare_digest(row.token_hash, _sha256(secret)):
        return None
    return Operator(row.name, row.role)


def open_session(db: FleetDB, operator: Operator, ttl_s: float) -> str:
    """A new session of `operator`; returns the session id for the cookie."""
    session_id = secrets.token_urlsafe(32)
    now_s = time.time()
    with db._writer.begin() as conn:
        # Expired sessions go here rather than in a timer: logins are rare and cheap.
        conn.execute(delete(operator_sessions).where(operator_sessions.c.expires_at < _now()))
        conn.execute(
            operator_sessions.insert().values(
                id_hash=_sha256(session_id),
                operator=operator.name,
                csrf=secrets.token_urlsafe(24),
                expires_at=datetime.fromtimestamp(now_s + ttl_s, tz=UTC),
            )
        )
    return session_id


def check_session(db: FleetDB, session_id: str) -> Operator | None:
    if not 0 < len(session_id) <= 128:
        return None
    with db.engine.connect() as conn:
        row = conn.execute(
            select(operators.c.name, operators.c.role, operator_sessions.c.csrf)
            .join(operators, operators.c.name == operator_sessions.c.operator)
            .where(operator_sessions.c.id_hash == _sha256(session_id))
            .where(operator_sessions.c.expires_at > _now())
        ).first()
    return Operator(row.name, row.role, row.csrf) if row is not None else None


def close_session(db: FleetDB, session_id: str) -> None:
    with db._writer.begin() as conn:
        conn.execute(
            delete(operator_sessions).where(operator_sessions.c.id_hash == _sha256(session_id))
        )


def list_operators(db: FleetDB) -> list[dict]:
    with db.engine.connect() as conn:
        tokens = dict(
            conn.execute(
                select(operator_tokens.c.operator, func.count()).group_by(
                    operator_tokens.c.operator
                )
            ).all()
        )
        rows = conn.execute(select(operators.c.name, operators.c.role).order_by(operators.c.name))
        return [{"name": r.name, "role": r.role, "tokens": tokens.get(r.name, 0)} for r in rows]
