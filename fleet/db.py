"""The fleet database through SQLAlchemy 2: PostgreSQL in production, SQLite embedded.

Tables:
- headings: every accepted record, unique by (vehicle, seq). Redelivered and resent records
  are dropped by ON CONFLICT DO NOTHING, so ingest is idempotent and any number of workers
  may write at once. SQLite: one table, primary key (vehicle, seq). PostgreSQL: partitioned
  by day, behind the key table heading_keys (vehicle, seq) that refuses duplicates across
  partitions (fleet/partitions.py); retention drops whole days.
- latest: one row per vehicle, replaced only by a record with a later `t` (ties: higher seq),
  so an old record arriving late (shared subscriptions do not keep order) never wins.
- vehicles: the registered vehicles (ingest refuses any other) and their HTTP ingest tokens,
  stored as salted scrypt hashes (empty for a vehicle registered without a token).
- status: each gateway's retained online/offline status (its last will says offline).
- rejects: counts of rejected records by (reason, vehicle).
- ingest_sessions: the MQTT client ids `serve` runs its workers under, per group, so a start
  with fewer workers or another prefix knows which persistent sessions to drain.
- broker_accounts: the broker's users (vehicles and ingest workers) with their password hashes
  in mosquitto's own format, from which `fleet broker-config` writes the broker's password
  and ACL files (fleet/broker_auth.py).
- operators, operator_tokens, operator_sessions: who may read the query API and the live
  page: argon2 password hashes, SHA-256 of API tokens and of session ids (fleet/operators.py).
- operator_groups, vehicle_groups: which groups operators and vehicles belong to, which
  decides the vehicles an operator sees (fleet/groups.py).

Times are timezone-aware UTC (timestamptz on PostgreSQL). `ingested_at` is the server time at
which the batch holding the record was written, taken before its transaction began: it orders
and identifies a worker's batches (the live page polls by it), it is not the commit time. A
worker that keeps a commit log (bench instrumentation: `fleet worker --commit-log`) writes,
after each commit, the batch's `ingested_at` as `stamp_us` with the time its commit
returned; that is what the ingest bench measures latency to.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import secrets
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import (
    BigInteger,
    Boolean,
    Column,
    DateTime,
    Double,
    Engine,
    Index,
    MetaData,
    PrimaryKeyConstraint,
    String,
    Table,
    delete,
    func,
    or_,
    select,
)
from sqlalchemy import exc as sa_exc
from sqlalchemy.dialects import postgresql, sqlite

from gyrogate.errors import GyrogateError
from gyrogate.fleet import partitions
from gyrogate.fleet.schema import NUMBER_RANGES, VEHICLE_RE, json_dumps, row_to_wire
from gyrogate.log import get_logger
from gyrogate.storage.engine import make_engine, writer
from gyrogate.vehicle_id import vehicle_id_problem

log = get_logger("gyrogate.fleet.db")
metadata = MetaData()
TS = DateTime(timezone=True)


def _record_columns() -> list[Column]:
    cols = [Column("t", TS, nullable=False)]
    cols += [Column(k, Double, nullable=True) for k in NUMBER_RANGES]
    cols += [Column(f"gyro_bias_{a}_dps", Double, nullable=True) for a in "xyz"]
    cols += [
        Column("mag_ok", Boolean, nullable=False),
        Column("gps_ok", Boolean, nullable=False),
        Column("method", String(32), nullable=False),
        Column("ingested_at", TS, nullable=False),
    ]
    return cols


headings = Table(
    "headings",
    metadata,
    Column("vehicle", String(64), nullable=False),
    Column("seq", BigInteger, nullable=False),
    *_record_columns(),
    PrimaryKeyConstraint("vehicle", "seq", name="headings_pk"),
    Index("headings_vehicle_t", "vehicle", "t"),
    # Retention's range on t: BRIN on PostgreSQL (rows arrive in about t order, and a BRIN
    # index costs next to nothing per insert where a B-tree on t is a third of the index work).
    Index("headings_t", "t", postgresql_using="brin"),
)

latest = Table(
    "latest",
    metadata,
    Column("vehicle", String(64), primary_key=True),
    Column("seq", BigInteger, nullable=False),
    *_record_columns(),
)

vehicles = Table(
    "vehicles",
    metadata,
    Column("id", String(64), primary_key=True),
    Column("token_salt", String(64), nullable=False),
    Column("token_hash", String(128), nullable=False),
    Column("created_at", TS, nullable=False),
)

status = Table(
    "status",
    metadata,
    Column("vehicle", String(64), primary_key=True),
    Column("online", Boolean, nullable=False),
    Column("t", TS, nullable=False),  # the gateway's time of the status message
    Column("received_at", TS, nullable=False),
)

rejects = Table(
    "rejects",
    metadata,
    Column("reason", String(32), nullable=False),
    Column("vehicle", String(64), nullable=False),
    Column("count", BigInteger, nullable=False),
    Column("last_at", TS, nullable=False),
    PrimaryKeyConstraint("reason", "vehicle", name="rejects_pk"),
)

ingest_sessions = Table(
    "ingest_sessions",
    metadata,
    Column("client_id", String(128), primary_key=True),
    Column("grp", String(128), nullable=False),  # shared-subscription group
    Column("host", String(255), nullable=False),  # where the `serve` that claimed it ran
    Column("claimed_at", TS, nullable=False),
)

broker_accounts = Table(
    "broker_accounts",
    metadata,
    Column("username", String(64), primary_key=True),
    Column("role", String(16), nullable=False),  # "vehicle" or "worker"
    Column("password_hash", String(255), nullable=False),  # mosquitto's $7$ PBKDF2-SHA512
    Column("created_at", TS, nullable=False),
)

operators = Table(
    "operators",
    metadata,
    Column("name", String(64), primary_key=True),
    Column("role", String(16), nullable=False),  # "read-only" or "admin"
    Column("password_hash", String(255), nullable=False),  # argon2id
    Column("created_at", TS, nullable=False),
)

operator_tokens = Table(
    "operator_tokens",
    metadata,
    Column("id", String(32), primary_key=True),
    Column("operator", String(64), nullable=False),
    Column("token_hash", String(64), nullable=False),  # SHA-256 of the 256-bit secret
    Column("created_at", TS, nullable=False),
)

operator_sessions = Table(
    "operator_sessions",
    metadata,
    Column("id_hash", String(64), primary_key=True),  # SHA-256 of the cookie's session id
    Column("operator", String(64), nullable=False),
    Column("csrf", String(64), nullable=False),
    Column("expires_at", TS, nullable=False),
)


def _membership(name: str, member: str) -> Table:
    """(member, group) pairs: who or what belongs to which group."""
    return Table(
        name,
        metadata,
        Column(member, String(64), nullable=False),
        Column("grp", String(64), nullable=False),
        PrimaryKeyConstraint(member, "grp", name=f"{name}_pk"),
        Index(f"{name}_grp", "grp"),
    )


# Who sees which vehicle (fleet/groups.py): operators and vehicles belong to groups.
operator_groups = _membership("operator_groups", "operator")
vehicle_groups = _membership("vehicle_groups", "vehicle")

RECORD_KEYS = [c.name for c in headings.columns]
# The partitioned table's columns (no primary key: heading_keys stands in for it).
_PG_HEADINGS_COLUMNS = ", ".join(
    f"{c.name} {c.type.compile(dialect=postgresql.dialect())}" + ("" if c.nullable else " NOT NULL")
    for c in headings.columns
)
PARTITION_DAYS_AHEAD = 2
_PG_TYPES = {
    "vehicle": "text",
    "seq": "bigint",
    "mag_ok": "boolean",
    "gps_ok": "boolean",
    "method": "text",
}
# PostgreSQL: the batch as one array literal per column (text parameters cast to arrays)
# unpacked by unnest: one statement of fixed text whatever the batch size. Each literal is
# the JSON text of the column's values with braces for brackets (orjson: numbers in their
# shortest exact form, `null` and `true`/`false` as PostgreSQL reads them; ids and methods
# are validated to need no escaping). The server parses that in half the time of a
# json_to_recordset of the same rows (11 -> 5 us a record, measured), which repeated every
# key name; psycopg's own list dumper for array parameters would cost the worker far more.
# `t` travels as Unix seconds; `ingested_at` is one parameter for the batch.
_WIRE_KEYS = [str(k) for k in RECORD_KEYS if k != "ingested_at"]


def _select() -> str:
    arrays = ", ".join(f"%(c_{k})s::{_PG_TYPES.get(k, 'float8')}[]" for k in _WIRE_KEYS)
    return "SELECT {}, %(at)s::timestamptz AS ingested_at FROM unnest({}) AS r({})".format(
        ", ".join("to_timestamp(r.t) AS t" if k == "t" else f"r.{k}" for k in _WIRE_KEYS),
        arrays,
        ", ".join(_WIRE_KEYS),
    )


def _column_literals(rows: Sequence[dict[str, Any]]) -> dict[str, str]:
    """The `c_<key>` parameters of _select: each column of validated rows as an array literal."""
    return {f"c_{k}": "{" + json_dumps([r[k] for r in rows])[1:-1] + "}" for k in _WIRE_KEYS}


_COLS = ", ".join(RECORD_KEYS)
# Both tables in one statement run outside an explicit transaction: a statement is atomic on
# its own, so a batch is one round trip instead of four (BEGIN, two statements, COMMIT). On
# an idle machine that is no faster; on a busy one each round trip waits for the server and
# the worker to be scheduled again. Rows are in (vehicle, seq) order and states in vehicle
# order, so workers take row locks within each table in the same order. PostgreSQL does not
# promise an order between the two CTEs (in practice the unreferenced `lat` runs after the
# outer query has drained `ins`); a deadlock across them needs two workers holding copies
# of the same record at once, is detected by the server, and is retried like any transient
# error (nothing is acknowledged before the statement returned).
# The key table decides what is new (its RETURNING feeds the row insert), so a record resent
# with another `t`, which would fall into another day's partition, is still refused.
_PG_INGEST = (
    f"WITH r AS MATERIALIZED ({_select()}), "
    "k AS (INSERT INTO heading_keys (vehicle, seq, t) SELECT vehicle, seq, t FROM r "
    "ON CONFLICT (vehicle, seq) DO NOTHING RETURNING vehicle, seq), "
    f"ins AS (INSERT INTO headings ({_COLS}) SELECT r.* FROM r JOIN k USING (vehicle, seq) "
    "RETURNING 1), "
    # Each vehicle's newest row of the batch, in vehicle order (the row locks' order).
    f"lat AS (INSERT INTO latest ({_COLS}) SELECT DISTINCT ON (vehicle) r.* FROM r "
    "ORDER BY vehicle, t DESC, seq DESC ON CONFLICT (vehicle) "
    "DO UPDATE SET "
    + ", ".join(f"{k} = EXCLUDED.{k}" for k in RECORD_KEYS if k != "vehicle")
    + " WHERE (EXCLUDED.t, EXCLUDED.seq) > (latest.t, latest.seq)) "
    "SELECT count(*) FROM ins"
)


SCRYPT = {"n": 2**14, "r": 8, "p": 1, "dklen": 32}
TOKEN_CACHE_S = 300.0
TOKEN_REFUSED_S = 60.0
TOKEN_REFUSED_MAX = 100_000  # bounded memory under a flood of distinct bad tokens


@dataclass(frozen=True)
class InsertResult:
    inserted: int
    duplicates: int


@dataclass
class StoreResult:
    """What `FleetDB.store` committed, and what the database refused for good."""

    inserted: int = 0
    duplicates: int = 0
    unstorable_rows: list[tuple[dict[str, Any], str]] = field(default_factory=list)
    unstorable_statuses: list[tuple[tuple[str, bool, float], str]] = field(default_factory=list)


class VehicleExists(GyrogateError, ValueError):
    """add_vehicle of a registered id without rotate=True."""


def is_permanent_error(exc: BaseException) -> bool:
    """True when retrying the same write cannot succeed: the database refuses the data.

    Data and integrity errors (a value too long for its column, out of a type's range, a
    check constraint) and an integer no driver can adapt (OverflowError). Everything else
    is worth a retry (connection lost, server restarting, lock timeout, disk full) or is a
    bug, never a reason to drop what was sent.
    """
    if isinstance(exc, sa_exc.DataError | sa_exc.IntegrityError):
        return True
    if isinstance(exc, sa_exc.StatementError) and not isinstance(exc, sa_exc.DBAPIError):
        exc = exc.orig if exc.orig is not None else exc
    return isinstance(exc, OverflowError)


def _utc(ts: float) -> datetime:
    return datetime.fromtimestamp(ts, tz=UTC)


_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def stamp_us(t: datetime | float) -> int:
    """`ingested_at` (a datetime as stored, or the Unix seconds it was made from) as integer
    microseconds since the epoch: exact, so the stamp a worker logs joins the stored rows."""
    dt = _utc(t) if isinstance(t, int | float) else _aware(t)
    return (dt - _EPOCH) // timedelta(microseconds=1)


def _aware(t: datetime) -> datetime:
    return t if t.tzinfo is not None else t.replace(tzinfo=UTC)


def _parse_token(token: str) -> tuple[str, tuple[str, str]] | None:
    """(vehicle, cache key) of a well-formed `<vehicle>.<secret>` token, else None."""
    vehicle, sep, secret = token.rpartition(".")
    if not sep or not VEHICLE_RE.fullmatch(vehicle) or not 0 < len(secret) <= 128:
        return None
    return vehicle, (vehicle, hashlib.sha256(secret.encode()).hexdigest())


def hash_token(secret: str, salt: str) -> str:
    return hashlib.scrypt(secret.encode(), salt=bytes.fromhex(salt), **SCRYPT).hex()


class FleetDB:
    """The fleet database; thread-safe (an engine with a connection pool)."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self._writer = writer(engine)
        self._autocommit = engine.execution_options(isolation_level="AUTOCOMMIT")
        self.dialect = engine.dialect.name
        self._insert = postgresql.insert if self.dialect == "postgresql" else sqlite.insert
        self._token_cache: dict[tuple[str, str], float] = {}
        self._token_refused: dict[tuple[str, str], float] = {}
        self._token_lock = threading.Lock()
        self._days: set[int] = set()  # PostgreSQL: days known to have their partition
        self._days_lock = threading.Lock()
        self._local = threading.local()  # pinned_ingest's connection of each thread

    @classmethod
    def open(cls, url: str, *, pg_schema: str | None = None) -> FleetDB:
        """Open (and create the tables of) a database URL or SQLite file path."""
        engine = make_engine(url, pg_schema=pg_schema, synchronous="NORMAL")
        if engine.dialect.name != "postgresql":
            metadata.create_all(engine, checkfirst=True)
            return cls(engine)
        with engine.begin() as conn:
            partitions.lock_ddl(conn)
            metadata.create_all(
                conn,
                tables=[t for t in metadata.sorted_tables if t is not headings],
                checkfirst=True,
            )
            kind = partitions.relkind(conn, "headings")
            if kind is None:
                partitions.create_tables(conn, _PG_HEADINGS_COLUMNS)
            elif kind == "r":
                moved = partitions.migrate(conn, _PG_HEADINGS_COLUMNS, list(RECORD_KEYS))
                log.info("headings migrated to day partitions", records=moved)
        db = cls(engine)
        db.create_partitions_ahead(PARTITION_DAYS_AHEAD)
        return db

    def close(self) -> None:
        self.engine.dispose()

    # --- ingest ---------------------------------------------------------------------------

    def insert_rows(
        self, rows: Sequence[dict[str, Any]], *, now_s: float | None = None
    ) -> InsertResult:
        """Store validated rows (fleet.schema) in one transaction; duplicates are ignored.

        Returns once the transaction is committed: only then may the sender be acknowledged.
        Rows are written in (vehicle, seq) order and latest states in vehicle order, so
        concurrent workers take row locks in the same order and do not deadlock.
        """
        if not rows:
            return InsertResult(0, 0)
        ingested_at = _utc(time.time() if now_s is None else now_s)
        ordered = sorted(rows, key=lambda d: (d["vehicle"], d["seq"]))
        if self.dialect == "postgresql":
            params = {"at": ingested_at, **_column_literals(ordered)}
            days = {partitions.day_of(r["t"]) for r in rows}
            self.ensure_partitions(days)
            try:
                inserted = self._pg_ingest(params)
            except sa_exc.IntegrityError as exc:
                if not _no_partition(exc):
                    raise
                # A partition this process knew of is gone (retention elsewhere dropped it):
                # not the data's fault, so look again and retry once.
                with self._days_lock:
                    self._days.clear()
                self.ensure_partitions(days)
                inserted = self._pg_ingest(params)
            return InsertResult(inserted, len(rows) - inserted)
        newest: dict[str, dict[str, Any]] = {}
        for r in rows:
            best = newest.get(r["vehicle"])
            if best is None or (r["t"], r["seq"]) > (best["t"], best["seq"]):
                newest[r["vehicle"]] = r
        states = sorted(newest.values(), key=lambda d: d["vehicle"])
        with self._writer.begin() as conn:
            db_rows = [dict(r, t=_utc(r["t"]), ingested_at=ingested_at) for r in ordered]
            inserted = len(conn.execute(self._sqlite_insert, db_rows).all())
            conn.execute(
                self._sqlite_latest,
                [dict(r, t=_utc(r["t"]), ingested_at=ingested_at) for r in states],
            )
        return InsertResult(inserted, len(rows) - inserted)

    def _pg_ingest(self, params: dict[str, Any]) -> int:
        if not getattr(self._local, "pinned", False):
            with self._autocommit.connect() as conn:
                return int(conn.exec_driver_sql(_PG_INGEST, params).scalar_one())
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = self._local.conn = self._autocommit.connect()
            # The pinned statement goes to psycopg's own cursor, kept with the connection:
            # SQLAlchemy's execution context and result set-up cost a batch ~0.1 ms of the
            # writer's CPU whatever its size, the bill of small batches at low latency.
            self._local.cursor = conn.connection.driver_connection.cursor()  # type: ignore[union-attr]
        try:
            cursor = self._local.cursor
            cursor.execute(_PG_INGEST, params, prepare=True)
            row = cursor.fetchone()
            return int(row[0])
        except BaseException as exc:
            # Whatever failed, the next statement starts from a checked-out (pinged) one.
            self._local.conn = self._local.cursor = None
            conn.close()
            dbapi_error = self.engine.dialect.loaded_dbapi.Error  # psycopg's
            if isinstance(exc, dbapi_error):
                # as SQLAlchemy raises it (IntegrityError, OperationalError, ...): the callers
                # classify SQLAlchemy's errors; the batch's literals stay out of the message
                raise sa_exc.DBAPIError.instance(
                    _PG_INGEST,
                    params,
                    exc,
                    dbapi_error,
                    hide_parameters=True,
                    dialect=self.engine.dialect,
                ) from exc
            raise

    @contextlib.contextmanager
    def pinned_ingest(self) -> Iterator[None]:
        """Within the block, this thread's ingest statements reuse one connection: no pool
        checkout and no liveness ping (a round trip to the server) per batch, which cost an
        ingest worker as much as the insert itself. A failed statement drops it. For a
        thread that does nothing but write batches (the MQTT writer); the HTTP threads take
        from the pool per request."""
        self._local.pinned = True
        try:
            yield
        finally:
            self._local.pinned = False
            conn, self._local.conn = getattr(self._local, "conn", None), None
            self._local.cursor = None
            if conn is not None:
                conn.close()

    def ensure_partitions(self, days: Iterable[int]) -> None:
        """PostgreSQL: create the day partitions (days since the epoch, UTC) not there yet."""
        if self.dialect != "postgresql":
            return
        with self._days_lock:
            missing = set(days) - self._days
        if not missing:
            return
        with self._writer.begin() as conn:
            have = partitions.ensure_days(conn, missing)
        with self._days_lock:
            self._days |= have

    def create_partitions_ahead(self, days_ahead: int, *, now_s: float | None = None) -> None:
        """PostgreSQL: the partitions of today and the next `days_ahead` days, so that the
        day's first records do not wait for DDL (and a clock a little ahead finds one)."""
        today = partitions.day_of(time.time() if now_s is None else now_s)
        self.ensure_partitions(range(today, today + days_ahead + 1))

    @property
    def _sqlite_insert(self):
        # RETURNING lists only the rows really inserted, through executemany too.
        return (
            sqlite.insert(headings)
            .on_conflict_do_nothing(index_elements=["vehicle", "seq"])
            .returning(headings.c.seq)
        )

    @property
    def _sqlite_latest(self):
        stmt = sqlite.insert(latest)
        ex = stmt.excluded
        newer = or_(ex.t > latest.c.t, (ex.t == latest.c.t) & (ex.seq > latest.c.seq))
        return stmt.on_conflict_do_update(
            index_elements=["vehicle"],
            set_={k: ex[k] for k in RECORD_KEYS if k != "vehicle"},
            where=newer,
        )

    def store(
        self,
        rows: Sequence[dict[str, Any]],
        statuses: Sequence[tuple[str, bool, float]] = (),
        *,
        now_s: float | None = None,
    ) -> StoreResult:
        """insert_rows and upsert_statuses, isolating what the database refuses for good.

        A write refused for a permanent reason (is_permanent_error) is split in halves until
        the refused rows or statuses stand alone; those come back in `unstorable_*` with the
        error, everything else is committed. A transient error propagates (nothing of the
        failing part is committed; resend or retry it). now_s: the rows' `ingested_at`
        (Unix s; None: now), the same for every part.
        """
        out = StoreResult()
        now_s = time.time() if now_s is None else now_s

        def write_rows(part: list[dict[str, Any]]) -> InsertResult:
            return self.insert_rows(part, now_s=now_s)

        self._store_part(list(rows), write_rows, out.unstorable_rows, out)
        self._store_part(list(statuses), self.upsert_statuses, out.unstorable_statuses, out)
        return out

    def _store_part(self, items: list, write, refused: list, out: StoreResult) -> None:
        if not items:
            return
        try:
            result = write(items)
        except Exception as exc:  # classified below; anything not permanent is re-raised
            if not is_permanent_error(exc):
                raise
            if len(items) == 1:
                refused.append((items[0], _short(exc)))
                return
            half = len(items) // 2
            self._store_part(items[:half], write, refused, out)
            self._store_part(items[half:], write, refused, out)
            return
        if isinstance(result, InsertResult):
            out.inserted += result.inserted
            out.duplicates += result.duplicates

    def add_reject_counts(self, counts: dict[tuple[str, str], int]) -> None:
        if not counts:
            return
        now = _utc(time.time())
        values = [
            {"reason": r, "vehicle": v, "count": n, "last_at": now}
            for (r, v), n in sorted(counts.items())
        ]
        stmt = self._insert(rejects).values(values)
        stmt = stmt.on_conflict_do_update(
            index_elements=["reason", "vehicle"],
            set_={"count": rejects.c.count + stmt.excluded["count"], "last_at": now},
        )
        with self._writer.begin() as conn:
            conn.execute(stmt)

    def upsert_statuses(self, statuses: Sequence[tuple[str, bool, float]]) -> None:
        """(vehicle, online, t_unix_s) of status messages; a row only moves forward in t."""
        if not statuses:
            return
        now = _utc(time.time())
        newest: dict[str, tuple[str, bool, float]] = {}
        for st in statuses:
            if st[0] not in newest or st[2] >= newest[st[0]][2]:
                newest[st[0]] = st
        values = [
            {"vehicle": v, "online": online, "t": _utc(t), "received_at": now}
            for v, online, t in sorted(newest.values())
        ]
        stmt = self._insert(status)
        ex = stmt.excluded
        stmt = stmt.on_conflict_do_update(
            index_elements=["vehicle"],
            set_={"online": ex.online, "t": ex.t, "received_at": ex.received_at},
            where=ex.t >= status.c.t,
        )
        with self._writer.begin() as conn:
            conn.execute(stmt, values)

    def statuses_since(self, after: datetime | None) -> list[dict[str, Any]]:
        """Status rows received after `after` (None: all)."""
        q = select(status)
        if after is not None:
            q = q.where(status.c.received_at > after)
        with self.engine.connect() as conn:
            return [_status(r._mapping) for r in conn.execute(q)]

    def reject_totals(self, vehicles_: Iterable[str] | None = None) -> dict[str, int]:
        """Reject counts by reason, of every vehicle (None) or of those given."""
        q = select(rejects.c.reason, func.sum(rejects.c.count)).group_by(rejects.c.reason)
        if vehicles_ is not None:
            q = q.where(rejects.c.vehicle.in_(sorted(vehicles_)))
        with self.engine.connect() as conn:
            return {r: int(n) for r, n in conn.execute(q)}

    def retention(self, max_age_s: float, *, now_s: float | None = None) -> int:
        """Remove records whose `t` is older than max_age_s; the latest table is kept.

        SQLite deletes them. PostgreSQL drops the day partitions that lie entirely before the
        cutoff (the day holding it is kept whole until the next day's pass): no row deletes,
        no bloat. Returns the records removed.
        """
        cutoff_s = (time.time() if now_s is None else now_s) - max_age_s
        cutoff = _utc(cutoff_s)
        if self.dialect == "postgresql":
            with self._writer.begin() as conn:
                removed = partitions.drop_before(conn, cutoff_s)
            with self._days_lock:
                self._days = {d for d in self._days if d >= partitions.day_of(cutoff_s)}
            return removed
        with self._writer.begin() as conn:
            return conn.execute(delete(headings).where(headings.c.t < cutoff)).rowcount

    # --- MQTT sessions of supervised workers --------------------------------------------

    def claim_sessions(self, group: str, host: str, client_ids: Sequence[str]) -> list[str]:
        """Record `client_ids` as the sessions `serve` runs in `group` (from `host`); returns
        the ids recorded before that are no longer among them (their sessions need a drain).

        Scoped by group, not by host: a changed hostname (a new container) changes the
        default client-id prefix, and those old sessions must be found too. So one `serve`
        with workers per group; workers on more machines are `fleet worker` units.
        """
        now = _utc(time.time())
        with self._writer.begin() as conn:
            q = select(ingest_sessions.c.client_id).where(ingest_sessions.c.grp == group)
            stale = sorted({r.client_id for r in conn.execute(q)} - set(client_ids))
            if client_ids:
                stmt = self._insert(ingest_sessions)
                stmt = stmt.on_conflict_do_update(
                    index_elements=["client_id"],
                    set_={"grp": group, "host": host, "claimed_at": now},
                )
                conn.execute(
                    stmt,
                    [{"client_id": c, "grp": group, "host": host, "claimed_at": now}
                     for c in sorted(client_ids)],
                )  # fmt: skip
        return stale

    def forget_session(self, client_id: str) -> None:
        """A drained and closed session: no longer to be drained."""
        with self._writer.begin() as conn:
            conn.execute(delete(ingest_sessions).where(ingest_sessions.c.client_id == client_id))

    # --- vehicles and tokens -------------------------------------------------------------

    def add_vehicle(self, vehicle: str, *, rotate: bool = False) -> str:
        """Register a vehicle and return its new token, shown only once.

        A registered vehicle keeps its token (VehicleExists) unless `rotate`: then the token
        is replaced and the old one stops working at once. The token is `<vehicle>.<secret>`:
        the vehicle part finds the row whose salted hash the secret must match.
        """
        problem = vehicle_id_problem(vehicle)
        if problem is not None:
            raise ValueError(problem)
        with self.engine.connect() as conn:
            exists = conn.execute(select(vehicles.c.id).where(vehicles.c.id == vehicle)).first()
        if exists is not None and not rotate:
            raise VehicleExists(
                f"vehicle {vehicle} is registered already and keeps its token;"
                " --rotate replaces it (the old one stops working)"
            )
        secret = secrets.token_urlsafe(32)
        salt = secrets.token_hex(16)
        row = {
            "id": vehicle,
            "token_salt": salt,
            "token_hash": hash_token(secret, salt),
            "created_at": _utc(time.time()),
        }
        stmt = self._insert(vehicles).values(row)
        stmt = stmt.on_conflict_do_update(
            index_elements=["id"], set_={"token_salt": salt, "token_hash": row["token_hash"]}
        )
        with self._writer.begin() as conn:
            conn.execute(stmt)
        with self._token_lock:
            self._token_cache = {k: v for k, v in self._token_cache.items() if k[0] != vehicle}
            self._token_refused = {k: v for k, v in self._token_refused.items() if k[0] != vehicle}
        return f"{vehicle}.{secret}"

    def register_vehicles(self, ids: Iterable[str]) -> None:
        """Register vehicles without an HTTP token (MQTT only); registered ones are kept."""
        values = []
        now = _utc(time.time())
        for vid in sorted(set(ids)):
            problem = vehicle_id_problem(vid)
            if problem is not None:
                raise ValueError(problem)
            values.append({"id": vid, "token_salt": "", "token_hash": "", "created_at": now})
        if not values:
            return
        stmt = self._insert(vehicles).on_conflict_do_nothing(index_elements=["id"])
        with self._writer.begin() as conn:
            conn.execute(stmt, values)

    def registered(self, ids: Iterable[str]) -> set[str]:
        """Those of `ids` that are registered vehicles."""
        wanted = sorted(set(ids))
        if not wanted:
            return set()
        with self.engine.connect() as conn:
            q = select(vehicles.c.id).where(vehicles.c.id.in_(wanted))
            return {r.id for r in conn.execute(q)}

    def registered_ids(self, max_ids: int) -> set[str] | None:
        """Every registered vehicle id, or None when there are more than max_ids."""
        with self.engine.connect() as conn:
            q = select(vehicles.c.id).limit(max_ids + 1)
            ids = {r.id for r in conn.execute(q)}
        return None if len(ids) > max_ids else ids

    def cached_token(self, token: str) -> str | bool | None:
        """What is known of a token without hashing: its vehicle when verified recently,
        False when malformed or refused recently, None when only verify_token can tell."""
        parsed = _parse_token(token)
        if parsed is None:
            return False
        vehicle, key = parsed
        now = time.monotonic()
        with self._token_lock:
            if self._token_cache.get(key, 0.0) > now:
                return vehicle
            if self._token_refused.get(key, 0.0) > now:
                return False
        return None

    def verify_token(self, token: str) -> str | None:
        """The vehicle a bearer token belongs to, or None.

        scrypt costs ~50 ms by design; a verified token is remembered (as its SHA-256) for
        TOKEN_CACHE_S so a gateway posting every second does not pay it each time, and a
        refused one for TOKEN_REFUSED_S so one sent again and again costs nothing either. An
        unknown vehicle is refused without hashing.
        """
        known = self.cached_token(token)
        if known is not None:
            return known or None
        vehicle, key = _parse_token(token)  # type: ignore[misc]
        secret = token.rpartition(".")[2]
        with self.engine.connect() as conn:
            row = conn.execute(
                select(vehicles.c.token_salt, vehicles.c.token_hash).where(vehicles.c.id == vehicle)
            ).first()
        now = time.monotonic()
        if row is None or not row.token_hash:  # unknown, or registered without a token
            return None
        if not hmac.compare_digest(hash_token(secret, row.token_salt), row.token_hash):
            with self._token_lock:
                if len(self._token_refused) >= TOKEN_REFUSED_MAX:
                    self._token_refused = {k: t for k, t in self._token_refused.items() if t > now}
                    if len(self._token_refused) >= TOKEN_REFUSED_MAX:
                        self._token_refused.clear()
                self._token_refused[key] = now + TOKEN_REFUSED_S
            return None
        with self._token_lock:
            self._token_cache[key] = now + TOKEN_CACHE_S
        return vehicle

    # --- queries ---------------------------------------------------------------------------

    def vehicles(self) -> list[dict[str, Any]]:
        """Every vehicle known (registered or heard from), with its latest state if any."""
        with self.engine.connect() as conn:
            registered = {r.id for r in conn.execute(select(vehicles.c.id))}
            states = {r.vehicle: r._mapping for r in conn.execute(select(latest))}
            links = {r.vehicle: _status(r._mapping) for r in conn.execute(select(status))}
        out = []
        for vid in sorted(registered | set(states) | set(links)):
            state = states.get(vid)
            link = links.get(vid)
            out.append(
                {
                    "vehicle": vid,
                    "registered": vid in registered,
                    "online": None if link is None else link["online"],
                    "latest": _state(state) if state is not None else None,
                }
            )
        return out

    def latest(self, vehicle: str) -> dict[str, Any] | None:
        with self.engine.connect() as conn:
            row = conn.execute(select(latest).where(latest.c.vehicle == vehicle)).first()
        return None if row is None else _state(row._mapping)

    def latest_since(self, after: datetime | None) -> tuple[list[dict[str, Any]], datetime | None]:
        """States ingested after `after` (None: all), and the newest ingested_at seen."""
        q = select(latest).order_by(latest.c.ingested_at)
        if after is not None:
            q = q.where(latest.c.ingested_at > after)
        with self.engine.connect() as conn:
            rows = [r._mapping for r in conn.execute(q)]
        newest = _aware(rows[-1]["ingested_at"]) if rows else after
        return [_state(r) for r in rows], newest

    def track(
        self, vehicle: str, start_s: float | None, end_s: float | None, limit: int = 100_000
    ) -> list[dict[str, Any]]:
        """A vehicle's records with start <= t < end (Unix s; None: open), in time order."""
        q = select(headings).where(headings.c.vehicle == vehicle)
        if start_s is not None:
            q = q.where(headings.c.t >= _utc(start_s))
        if end_s is not None:
            q = q.where(headings.c.t < _utc(end_s))
        q = q.order_by(headings.c.t, headings.c.seq).limit(limit)
        with self.engine.connect() as conn:
            return [row_to_wire(r._mapping) for r in conn.execute(q)]

    def stored_keys(
        self, vehicles_: Iterable[str] | None = None
    ) -> list[tuple[str, int, datetime]]:
        """(vehicle, seq, ingested_at) of stored records (benchmarks and tests)."""
        q = select(headings.c.vehicle, headings.c.seq, headings.c.ingested_at)
        if vehicles_ is not None:
            q = q.where(headings.c.vehicle.in_(list(vehicles_)))
        with self.engine.connect() as conn:
            return [(v, s, _aware(t)) for v, s, t in conn.execute(q)]

    def count(self) -> int:
        with self.engine.connect() as conn:
            return int(conn.execute(select(func.count()).select_from(headings)).scalar_one())


def _no_partition(exc: BaseException) -> bool:
    """PostgreSQL refused a row for want of a partition for its day (check_violation)."""
    orig = getattr(exc, "orig", None)
    return getattr(orig, "sqlstate", None) == "23514" and "no partition" in str(orig)


def _short(exc: BaseException) -> str:
    """An error in one line, without the statement and parameters SQLAlchemy appends."""
    orig = getattr(exc, "orig", None) or exc
    return f"{type(orig).__name__}: {str(orig).splitlines()[0] if str(orig) else ''}"[:200]


def _iso(t: datetime) -> str:
    return _aware(t).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _status(row) -> dict[str, Any]:
    return {
        "vehicle": row["vehicle"],
        "online": bool(row["online"]),
        "t": _iso(row["t"]),
        "received_at": _iso(row["received_at"]),
    }


def _state(row) -> dict[str, Any]:
    out = row_to_wire(row)
    out["ingested_at"] = (
        _aware(row["ingested_at"]).isoformat(timespec="milliseconds").replace("+00:00", "Z")
    )
    return out
