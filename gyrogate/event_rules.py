"""A driving event on the wire: the message and the rules it must meet.

An event (harsh braking, acceleration, cornering, an impact: estimator.events.DrivingEvent)
goes to the fleet as one JSON object, version 1, on `gyrogate/v1/<vehicle>/event` (MQTT QoS 1)
or in a JSON array to the HTTP ingest, ahead of the routine heading records
(storage.event_outbox). Same style and reasons as the heading record's rules
(gyrogate.record_rules): the gateway checks a message before it sends it, the fleet on
receipt; `check_event` returns it as a row or raises RecordInvalid.

    {"v": 1, "type": "event", "vehicle": "car-001", "seq": 7, "kind": "impact",
     "t": "<ISO-8601 UTC of the start>", "duration_s": .., "peak_g": .., "delta_v_mps": ..,
     "speed_before_mps": .., "speed_after_mps": .., "heading_deg": .., "lat": .., "lon": ..,
     "saturated": false, "gps_checked": true, "edr_id": 3}

`(vehicle, seq)` is unique (the seq survives restarts: the outbox's row id); `edr_id` names
the event data recorder's window of a crash (null for any other event). None means no value.
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import UTC, datetime, timedelta
from typing import Any

from gyrogate.floats import finite_or_none
from gyrogate.record_rules import SEQ_MAX, T_MIN, RecordInvalid, check_vehicle, parse_time

EVENT_VERSION = 1
EVENT_TYPE = "event"
EVENT_KINDS = ("braking", "acceleration", "cornering", "impact")
# Field -> (min, max, max_inclusive); each may be null.
EVENT_RANGES: dict[str, tuple[float, float, bool]] = {
    "duration_s": (0.0, 600.0, True),
    "peak_g": (0.0, 100.0, True),
    "delta_v_mps": (-150.0, 150.0, True),
    "speed_before_mps": (0.0, 150.0, True),
    "speed_after_mps": (0.0, 150.0, True),
    "heading_deg": (0.0, 360.0, False),
    "lat": (-90.0, 90.0, True),
    "lon": (-180.0, 180.0, True),
}
EVENT_REQUIRED = (
    "v", "type", "vehicle", "seq", "kind", "t", *EVENT_RANGES, "saturated", "gps_checked",
    "edr_id",
)  # fmt: skip


def utc_text(t_unix_s: float) -> str:
    """ISO-8601 UTC with a Z, whole milliseconds rounded (as the heading record's `t`)."""
    ms = round(t_unix_s * 1000.0)
    t = datetime.fromtimestamp(ms // 1000, tz=UTC) + timedelta(milliseconds=ms % 1000)
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _finite_or_none(x: Any) -> float | None:
    # an event's fields may arrive as numbers or numeric strings
    return finite_or_none(None if x is None else float(x))


def event_message(
    vehicle: str, seq: int, event: Mapping[str, Any], edr_id: int | None = None
) -> dict[str, Any]:
    """The wire message of one event (DrivingEvent.to_dict(): times UTC Unix s)."""
    heading = _finite_or_none(event.get("heading_deg"))
    return {
        "v": EVENT_VERSION,
        "type": EVENT_TYPE,
        "vehicle": vehicle,
        "seq": int(seq),
        "kind": event["kind"],
        "t": utc_text(float(event["start_s"])),
        "duration_s": float(event["end_s"]) - float(event["start_s"]),
        "peak_g": _finite_or_none(event.get("peak_g")),
        "delta_v_mps": _finite_or_none(event.get("delta_v_mps")),
        "speed_before_mps": _finite_or_none(event.get("speed_before_mps")),
        "speed_after_mps": _finite_or_none(event.get("speed_after_mps")),
        "heading_deg": None if heading is None else heading % 360.0,
        "lat": _finite_or_none(event.get("lat_deg")),
        "lon": _finite_or_none(event.get("lon_deg")),
        "saturated": bool(event.get("saturated", False)),
        "gps_checked": bool(event.get("gps_checked", False)),
        "edr_id": None if edr_id is None else int(edr_id),
    }


def _integer(obj: Mapping[str, Any], key: str, lo: int, hi: int) -> int:
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, int):
        raise RecordInvalid("wrong_type", f"{key} must be an integer")
    if not lo <= value <= hi:
        raise RecordInvalid("out_of_range", f"{key}={value} not in [{lo}, {hi}]")
    return value


def check_event(
    obj: Any, *, expected_vehicle: str | None = None, latest_t_s: float | None = None
) -> dict[str, Any]:
    """One event message as a row (t in UTC Unix s); raises RecordInvalid with one of
    record_rules.RECORD_REASONS. expected_vehicle, latest_t_s: as check_record's."""
    if not isinstance(obj, dict):
        raise RecordInvalid(
            "not_an_object", f"an event must be an object, got {type(obj).__name__}"
        )
    missing = [k for k in EVENT_REQUIRED if k not in obj]
    if missing:
        raise RecordInvalid("missing_field", "missing " + ", ".join(missing))
    if _integer(obj, "v", 0, SEQ_MAX) != EVENT_VERSION:
        raise RecordInvalid("unknown_version", f"v={obj['v']} (this side speaks {EVENT_VERSION})")
    if obj["type"] != EVENT_TYPE:
        raise RecordInvalid("wrong_type", f"type must be {EVENT_TYPE!r}")
    vehicle = check_vehicle(obj, expected_vehicle, "event")
    row: dict[str, Any] = {"vehicle": vehicle, "seq": _integer(obj, "seq", 0, SEQ_MAX)}
    if obj["kind"] not in EVENT_KINDS:
        raise RecordInvalid("out_of_range", f"kind {str(obj['kind'])[:40]!r} is not an event kind")
    row["kind"] = obj["kind"]
    t_s = parse_time(obj["t"])
    if t_s < T_MIN or (latest_t_s is not None and t_s > latest_t_s):
        raise RecordInvalid("bad_time", f"t={obj['t']!r} outside [2010-01-01, now + max_future_s]")
    row["t"] = t_s
    for key, (lo, hi, inclusive) in EVENT_RANGES.items():
        value = obj[key]
        if value is not None:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise RecordInvalid("wrong_type", f"{key} must be a number or null")
            try:
                value = float(value)
            except OverflowError:  # an integer literal beyond any double
                raise RecordInvalid("out_of_range", f"{key} is beyond any float") from None
            if not (lo <= value <= hi) or (not inclusive and value == hi):
                raise RecordInvalid("out_of_range", f"{key}={value} not in [{lo}, {hi}]")
        row[key] = value
    for key in ("saturated", "gps_checked"):
        if not isinstance(obj[key], bool):
            raise RecordInvalid("wrong_type", f"{key} must be true or false")
        row[key] = obj[key]
    row["edr_id"] = None if obj["edr_id"] is None else _integer(obj, "edr_id", 1, SEQ_MAX)
    return row
