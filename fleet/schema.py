"""Validation of incoming heading records (docs/design.md "Interfaces", version 1).

Wire batch format (MQTT payload of `gyrogate/v1/<vehicle>/heading` and HTTP body of
`POST /api/v1/records`): UTF-8 JSON, canonically an array of record objects,
`[{"v":1,"vehicle":"car-001","seq":41,...},{"v":1,...,"seq":42,...}]`. Also accepted: the
envelope `{"records":[...]}` and a lone record object. A batch holds one vehicle's records;
each record names its vehicle, which must equal the topic's (MQTT) or the token's (HTTP).

Every record is checked on its own: the good ones of a batch are stored, each bad one is
rejected with one reason from REASONS. Nothing here raises on input: `validate_batch` always
returns a BatchResult. Unknown keys are ignored (forward compatible within version 1).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

# The per-record rules live in the root package: the gateway checks its records against the
# same ones before sending (a record the fleet would refuse is parked there, not lost).
from gyrogate.record_rules import (
    GYRO_BIAS_MAX_DPS,
    METHOD_RE,
    NUMBER_RANGES,
    RECORD_REASONS,
    RECORD_VERSION,
    REQUIRED,
    SEQ_MAX,
    T_MIN,
    check_record,
    parse_time,
    vehicle_problem,
)
from gyrogate.record_rules import RecordInvalid as _Invalid
from gyrogate.vehicle_id import VEHICLE_ID_RE, vehicle_id_problem

try:
    import orjson
except ImportError:  # the `fleet` extra brings it; the standard library does the same, slower
    orjson = None

__all__ = [
    "GYRO_BIAS_MAX_DPS",
    "METHOD_RE",
    "NUMBER_RANGES",
    "REASONS",
    "RECORD_VERSION",
    "REQUIRED",
    "SEQ_MAX",
    "T_MIN",
    "VEHICLE_RE",
    "BatchResult",
    "Limits",
    "Reject",
    "parse_time",
    "row_to_wire",
    "validate_batch",
    "validate_record",
    "validate_status",
]

# Topic-safe (no MQTT wildcards or separators), bounded: the rule the gateway applies too.
VEHICLE_RE = VEHICLE_ID_RE

REASONS = (
    "oversize",
    "bad_json",
    "bad_envelope",
    "too_many_records",
    *RECORD_REASONS,  # one record's reasons, from the rules the gateway applies too
    "unknown_vehicle",
    "unstorable",
)


@dataclass(frozen=True)
class Limits:
    """Bounds on what a sender may send.

    max_payload_bytes: a batch larger than this is rejected unread, default 512 KiB
        (1000 records of ~300 bytes fit).
    max_records: records per batch, default 1000.
    max_future_s: how far a record's time may lie ahead of the server clock, default 600 s
        (GPS time is exact; this only catches nonsense).
    """

    max_payload_bytes: int = 512 * 1024
    max_records: int = 1000
    max_future_s: float = 600.0


@dataclass(frozen=True)
class Reject:
    reason: str
    detail: str
    index: int | None = None  # position in the batch; None: the whole payload


@dataclass
class BatchResult:
    """Accepted rows (ready for fleet.db) and rejects, in batch order."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    rejects: list[Reject] = field(default_factory=list)
    row_indexes: list[int] = field(default_factory=list)  # position in the batch of each row


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


def _json_loads(payload: bytes | str) -> Any:
    """Parse a batch: orjson when installed (3x faster), the standard library otherwise.

    Input orjson refuses (NaN, integers beyond 64 bits, ...) is parsed again by `json`, so
    what is accepted and every reject's reason are those of the standard library.
    """
    if orjson is not None:
        try:
            return orjson.loads(payload)
        except orjson.JSONDecodeError:
            pass
    return json.loads(payload, parse_constant=_reject_constant)


def json_dumps(obj: Any) -> str:
    """JSON text of validated rows (plain str, int, float, bool, None)."""
    if orjson is not None:
        return orjson.dumps(obj).decode()
    return json.dumps(obj, separators=(",", ":"))


def validate_record(
    obj: Any, expected_vehicle: str | None, limits: Limits, now_s: float
) -> dict[str, Any]:
    """One record as a database row (fleet.db column names); raises _Invalid."""
    return check_record(
        obj, expected_vehicle=expected_vehicle, latest_t_s=now_s + limits.max_future_s
    )


def validate_batch(
    payload: bytes | str,
    expected_vehicle: str | None = None,
    limits: Limits = Limits(),
    clock: Callable[[], float] = time.time,
) -> BatchResult:
    """Parse and check one wire batch; never raises on any input.

    expected_vehicle: the vehicle of the topic or of the HTTP token (None: not checked).
    """
    result = BatchResult()
    try:
        problem = None if expected_vehicle is None else vehicle_problem(expected_vehicle)
        if problem is not None:
            # The topic (or token) itself names no valid vehicle: nothing under it can be stored.
            result.rejects.append(Reject("bad_vehicle", problem))
            return result
        if len(payload) > limits.max_payload_bytes:
            result.rejects.append(
                Reject("oversize", f"{len(payload)} bytes > {limits.max_payload_bytes}")
            )
            return result
        try:
            doc = _json_loads(payload)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            result.rejects.append(Reject("bad_json", str(exc)[:200]))
            return result
        if isinstance(doc, dict) and "records" in doc:
            doc = doc["records"]
        elif isinstance(doc, dict):
            doc = [doc]
        if not isinstance(doc, list):
            result.rejects.append(
                Reject("bad_envelope", f"expected an array of records, got {type(doc).__name__}")
            )
            return result
        if len(doc) > limits.max_records:
            result.rejects.append(
                Reject("too_many_records", f"{len(doc)} records > {limits.max_records}")
            )
            return result
        now_s = clock()
        for i, obj in enumerate(doc):
            try:
                result.rows.append(validate_record(obj, expected_vehicle, limits, now_s))
                result.row_indexes.append(i)
            except _Invalid as exc:
                result.rejects.append(Reject(exc.reason, exc.detail, i))
            except Exception as exc:  # a bug must cost this record only, not its batch
                result.rejects.append(
                    Reject("wrong_type", f"unexpected {type(exc).__name__}: {exc}"[:200], i)
                )
    except Exception as exc:  # a bug here must not take a worker down: count it as bad input
        result.rejects.append(Reject("bad_envelope", f"unexpected {type(exc).__name__}: {exc}"))
    return result


def validate_status(
    payload: bytes | str,
    expected_vehicle: str,
    clock: Callable[[], float] = time.time,
    limits: Limits = Limits(),
) -> tuple[bool, float] | Reject:
    """A gateway status message `{"v":1,"vehicle":..,"online":bool,"t_unix_s":..}`:
    (online, t_unix_s), or the Reject; never raises. The vehicle follows the record rule,
    and the time the records' bounds (limits.max_future_s)."""
    try:
        if len(payload) > 4096:
            return Reject("oversize", f"status of {len(payload)} bytes")
        try:
            doc = json.loads(payload, parse_constant=_reject_constant)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            return Reject("bad_json", str(exc)[:200])
        problem = vehicle_id_problem(expected_vehicle)
        if problem is not None:
            return Reject("bad_vehicle", problem)
        if not isinstance(doc, dict):
            return Reject("not_an_object", "a status must be an object")
        v = doc.get("v")
        if isinstance(v, bool) or v != RECORD_VERSION:
            return Reject("unknown_version", f"status v={str(v)[:20]!r}")
        vehicle = doc.get("vehicle")
        problem = vehicle_id_problem(vehicle)
        if problem is not None:
            return Reject("bad_vehicle", problem)
        if vehicle != expected_vehicle:
            return Reject("vehicle_mismatch", "status of another vehicle than its topic")
        online, t = doc.get("online"), doc.get("t_unix_s")
        if not isinstance(online, bool):
            return Reject("wrong_type", "online must be true or false")
        if isinstance(t, bool) or not isinstance(t, int | float):
            return Reject("wrong_type", "t_unix_s must be a number")
        if not T_MIN <= t <= clock() + limits.max_future_s:
            return Reject("bad_time", f"status t_unix_s={str(t)[:40]}")
        return online, float(t)
    except Exception as exc:
        return Reject("bad_envelope", f"unexpected {type(exc).__name__}: {exc}")


def row_to_wire(row: dict[str, Any]) -> dict[str, Any]:
    """A stored row back in the wire form (the query API and the live page speak it)."""
    t = row["t"]
    if isinstance(t, int | float):
        t = datetime.fromtimestamp(t, tz=UTC)
    elif t.tzinfo is None:
        t = t.replace(tzinfo=UTC)
    out = {
        "v": RECORD_VERSION,
        "vehicle": row["vehicle"],
        "seq": row["seq"],
        "t": t.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
    }
    for key in NUMBER_RANGES:
        value = row[key]
        out[key] = None if value is None or math.isnan(value) else value
    out["gyro_bias_dps"] = [row[f"gyro_bias_{a}_dps"] for a in "xyz"]
    out["mag_ok"] = bool(row["mag_ok"])
    out["gps_ok"] = bool(row["gps_ok"])
    out["method"] = row["method"]
    return out
