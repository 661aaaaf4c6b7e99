"""What makes a heading record valid on the wire: the rules the fleet applies on ingest.

The gateway checks every record against them before it sends it (uplink.pump), the fleet on
receipt (fleet.schema), so that a record the fleet would refuse is parked in the gateway's
outbox with the fleet's reason instead of being acknowledged by the broker and lost: an MQTT
PUBACK only says that the broker has the message, not that the fleet took it.

`check_record(obj)` takes the JSON object of one record (HeadingRecord.to_wire, or a decoded
payload) and returns it as a row for the fleet database, or raises RecordInvalid with one
reason of REASONS and a detail. Pure: no I/O, no clock (the caller passes the latest time it
accepts).
"""

from __future__ import annotations

import functools
import re
from datetime import UTC, datetime, timedelta
from typing import Any

from gyrogate.errors import GyrogateError
from gyrogate.vehicle_id import vehicle_id_problem

RECORD_VERSION = 1
# Field -> (min, max, max_inclusive). None on the wire means "no value" (no fix, no estimate).
NUMBER_RANGES: dict[str, tuple[float, float, bool]] = {
    "lat": (-90.0, 90.0, True),
    "lon": (-180.0, 180.0, True),
    "speed_mps": (0.0, 150.0, True),
    "cog_deg": (0.0, 360.0, False),
    "heading_deg": (0.0, 360.0, False),
    "heading_sigma_deg": (0.0, 360.0, True),
    "pitch_deg": (-90.0, 90.0, True),
    "roll_deg": (-180.0, 180.0, True),
}
GYRO_BIAS_MAX_DPS = 500.0
REQUIRED = (
    "v",
    "vehicle",
    "seq",
    "t",
    *NUMBER_RANGES,
    "gyro_bias_dps",
    "mag_ok",
    "gps_ok",
    "method",
)
METHOD_RE = re.compile(r"[a-z0-9_]{1,32}")
_REQUIRED_SET = frozenset(REQUIRED)
_NUMBER_CHECKS = tuple((k, lo, hi, inclusive) for k, (lo, hi, inclusive) in NUMBER_RANGES.items())
SEQ_MAX = 2**63 - 1
T_MIN = datetime(2010, 1, 1, tzinfo=UTC).timestamp()

# The reasons of one record (a whole payload has more: see fleet.schema.REASONS).
RECORD_REASONS = (
    "not_an_object",
    "missing_field",
    "wrong_type",
    "out_of_range",
    "unknown_version",
    "bad_vehicle",
    "vehicle_mismatch",
    "bad_time",
)


class RecordInvalid(GyrogateError, ValueError):
    """A record the fleet refuses: `reason` (one of RECORD_REASONS) and a `detail`."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# Cached: each record of a batch names the same vehicle, checked once.
_vehicle_problem = functools.lru_cache(maxsize=4096)(vehicle_id_problem)


def vehicle_problem(vehicle: Any) -> str | None:
    """vehicle_id_problem, cached for the ids a fleet sees again and again (a str only)."""
    return _vehicle_problem(vehicle) if type(vehicle) is str else vehicle_id_problem(vehicle)


def _number(obj: dict, key: str) -> float | None:
    value = obj[key]
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RecordInvalid(
            "wrong_type", f"{key} must be a number or null, got {type(value).__name__}"
        )
    try:
        value = float(value)
    except OverflowError:  # an integer literal beyond any double, e.g. 10**400
        raise RecordInvalid("out_of_range", f"{key} is an integer beyond any float") from None
    lo, hi, hi_inclusive = NUMBER_RANGES[key]
    if not (lo <= value <= hi) or (not hi_inclusive and value == hi):
        bracket = "]" if hi_inclusive else ")"
        raise RecordInvalid("out_of_range", f"{key}={value} not in [{lo}, {hi}{bracket}")
    return value


def check_vehicle(obj: dict, expected_vehicle: str | None, what: str = "record") -> str:
    """The `vehicle` of a record (or of an event message: `what`), checked against the
    vehicle-id rule and the vehicle it came under (None: any)."""
    vehicle = obj["vehicle"]
    if not isinstance(vehicle, str):
        raise RecordInvalid("wrong_type", "vehicle must be a string")
    problem = _vehicle_problem(vehicle)
    if problem is not None:
        raise RecordInvalid("bad_vehicle", problem)
    if expected_vehicle is not None and vehicle != expected_vehicle:
        raise RecordInvalid("vehicle_mismatch", f"{what} of {vehicle!r} under {expected_vehicle!r}")
    return vehicle


@functools.lru_cache(maxsize=4096)
def _whole_second_s(head: str) -> int | None:
    """Unix seconds of `YYYY-MM-DDTHH:MM:SS` read as UTC, or None where that is no time."""
    try:
        t = datetime.fromisoformat(head + "+00:00")
    except ValueError:
        return None
    return (t - _EPOCH) // _SECOND


_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
_SECOND = timedelta(seconds=1)


def _usual_time_s(text: str) -> float | None:
    """The gateway's own form, `2026-05-01T12:00:00.123Z`, by its second (cached: the
    records of a second share it) and milliseconds; None for any other text. The value is
    the one parse_time's general path gives, datetime.timestamp()'s integer microseconds
    / 1e6."""
    if (
        len(text) == 24
        and text[19] == "."
        and text[23] == "Z"
        and text[20:23].isdecimal()
        and text[20:23].isascii()
    ):
        second_s = _whole_second_s(text[:19])
        if second_s is not None:
            return (second_s * 1_000_000 + int(text[20:23]) * 1000) / 1_000_000
    return None


def parse_time(text: Any) -> float:
    """UTC Unix seconds of an ISO-8601 time with a UTC designator (Z or +00:00)."""
    if type(text) is str:
        t_s = _usual_time_s(text)
        if t_s is not None:
            return t_s
    if not isinstance(text, str):
        raise RecordInvalid("wrong_type", f"t must be a string, got {type(text).__name__}")
    if len(text) > 40:
        raise RecordInvalid("bad_time", "t is too long")
    try:
        t = datetime.fromisoformat(text[:-1] + "+00:00" if text.endswith("Z") else text)
    except ValueError:
        raise RecordInvalid("bad_time", f"t={text!r} is not ISO-8601") from None
    if t.tzinfo is None or t.utcoffset().total_seconds() != 0:  # type: ignore[union-attr]
        raise RecordInvalid("bad_time", f"t={text!r} is not UTC")
    return t.timestamp()


def _usual_row(
    obj: dict[str, Any], expected_vehicle: str | None, latest_t_s: float | None
) -> dict[str, Any] | None:
    """The row of a record in the usual shape (every number a float well in range, the
    gateway's time form), or None: check_record's field-by-field path decides the rest,
    every reject included. The same checks, written out for the thousands a second a fleet
    worker takes."""
    try:
        v, vehicle, seq, text = obj["v"], obj["vehicle"], obj["seq"], obj["t"]
        lat, lon, speed, cog = obj["lat"], obj["lon"], obj["speed_mps"], obj["cog_deg"]
        heading, sigma = obj["heading_deg"], obj["heading_sigma_deg"]
        pitch, roll, bias = obj["pitch_deg"], obj["roll_deg"], obj["gyro_bias_dps"]
        mag_ok, gps_ok, method = obj["mag_ok"], obj["gps_ok"], obj["method"]
    except KeyError:
        return None
    if not (
        type(v) is int
        and v == RECORD_VERSION
        and type(vehicle) is str
        and (expected_vehicle is None or vehicle == expected_vehicle)
        and type(seq) is int
        and 0 <= seq <= SEQ_MAX
        and type(text) is str
        and type(lat) is float
        and -90.0 <= lat <= 90.0
        and type(lon) is float
        and -180.0 <= lon <= 180.0
        and type(speed) is float
        and 0.0 <= speed <= 150.0
        and type(cog) is float
        and 0.0 <= cog < 360.0
        and type(heading) is float
        and 0.0 <= heading < 360.0
        and type(sigma) is float
        and 0.0 <= sigma <= 360.0
        and type(pitch) is float
        and -90.0 <= pitch <= 90.0
        and type(roll) is float
        and -180.0 <= roll <= 180.0
        and type(bias) is list
        and len(bias) == 3
        and type(mag_ok) is bool
        and type(gps_ok) is bool
        and type(method) is str
        and METHOD_RE.fullmatch(method)
        and _vehicle_problem(vehicle) is None
    ):
        return None
    bx, by, bz = bias
    if not (
        type(bx) is float
        and type(by) is float
        and type(bz) is float
        and abs(bx) <= GYRO_BIAS_MAX_DPS
        and abs(by) <= GYRO_BIAS_MAX_DPS
        and abs(bz) <= GYRO_BIAS_MAX_DPS
    ):
        return None
    t_s = _usual_time_s(text)
    if t_s is None or t_s < T_MIN or (latest_t_s is not None and t_s > latest_t_s):
        return None
    return {
        "vehicle": vehicle,
        "seq": seq,
        "t": t_s,
        "lat": lat,
        "lon": lon,
        "speed_mps": speed,
        "cog_deg": cog,
        "heading_deg": heading,
        "heading_sigma_deg": sigma,
        "pitch_deg": pitch,
        "roll_deg": roll,
        "gyro_bias_x_dps": bx,
        "gyro_bias_y_dps": by,
        "gyro_bias_z_dps": bz,
        "mag_ok": mag_ok,
        "gps_ok": gps_ok,
        "method": method,
    }


def check_record(
    obj: Any, *, expected_vehicle: str | None = None, latest_t_s: float | None = None
) -> dict[str, Any]:
    """One record as a fleet database row; raises RecordInvalid.

    expected_vehicle: the vehicle of the MQTT topic or of the HTTP token (None: any).
    latest_t_s: the latest record time accepted (UTC Unix s; the fleet: its clock plus
        max_future_s). None: no upper bound, for a gateway whose own clock may be wrong.
    """
    if type(obj) is dict:
        usual = _usual_row(obj, expected_vehicle, latest_t_s)
        if usual is not None:
            return usual
    if not isinstance(obj, dict):
        raise RecordInvalid(
            "not_an_object", f"a record must be an object, got {type(obj).__name__}"
        )
    if not obj.keys() >= _REQUIRED_SET:
        missing = [k for k in REQUIRED if k not in obj]
        raise RecordInvalid("missing_field", "missing " + ", ".join(missing))
    v = obj["v"]
    if isinstance(v, bool) or not isinstance(v, int):
        raise RecordInvalid("wrong_type", "v must be an integer")
    if v != RECORD_VERSION:
        raise RecordInvalid("unknown_version", f"v={v} (this server speaks {RECORD_VERSION})")
    vehicle = check_vehicle(obj, expected_vehicle)
    seq = obj["seq"]
    if isinstance(seq, bool) or not isinstance(seq, int):
        raise RecordInvalid("wrong_type", "seq must be an integer")
    if not 0 <= seq <= SEQ_MAX:
        raise RecordInvalid("out_of_range", f"seq={seq} not in [0, 2^63)")
    t_s = parse_time(obj["t"])
    if t_s < T_MIN or (latest_t_s is not None and t_s > latest_t_s):
        raise RecordInvalid("bad_time", f"t={obj['t']!r} outside [2010-01-01, now + max_future_s]")
    row: dict[str, Any] = {"vehicle": vehicle, "seq": seq, "t": t_s}
    for key, lo, hi, hi_inclusive in _NUMBER_CHECKS:
        value = obj[key]
        # The common case inline (a float well in range: the fleet checks thousands a second);
        # anything else, and every reject, through _number.
        if type(value) is float and (lo <= value < hi or (hi_inclusive and value == hi)):
            row[key] = value
        else:
            row[key] = _number(obj, key)
    bias = obj["gyro_bias_dps"]
    if not isinstance(bias, list) or len(bias) != 3:
        raise RecordInvalid("wrong_type", "gyro_bias_dps must be a list of 3")
    for axis, b in zip("xyz", bias, strict=True):
        if b is not None and (isinstance(b, bool) or not isinstance(b, int | float)):
            raise RecordInvalid("wrong_type", "gyro_bias_dps items must be numbers or null")
        if b is not None and not abs(b) <= GYRO_BIAS_MAX_DPS:
            raise RecordInvalid("out_of_range", f"gyro_bias_dps {b} beyond {GYRO_BIAS_MAX_DPS}")
        row[f"gyro_bias_{axis}_dps"] = None if b is None else float(b)
    for key in ("mag_ok", "gps_ok"):
        if not isinstance(obj[key], bool):
            raise RecordInvalid("wrong_type", f"{key} must be true or false")
        row[key] = obj[key]
    method = obj["method"]
    if not isinstance(method, str):
        raise RecordInvalid("wrong_type", "method must be a string")
    if not METHOD_RE.fullmatch(method):
        raise RecordInvalid("out_of_range", f"method {method[:40]!r} is not a method name")
    row["method"] = method
    return row


def record_problem(obj: Any, expected_vehicle: str | None = None) -> str | None:
    """`reason: detail` when the fleet would refuse this record (no time bound), else None."""
    try:
        check_record(obj, expected_vehicle=expected_vehicle)
    except RecordInvalid as exc:
        return str(exc)
    return None
