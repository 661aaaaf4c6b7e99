"""Encoders of the gpsd JSON protocol (the subset local navigation software uses) and of the
NMEA heading sentence $HCHDT. Pure functions: objects in, bytes or dicts out.

gpsd speaks newline-terminated JSON objects, each with a "class": VERSION (sent on connect),
DEVICES and WATCH (the answer to ?WATCH=...), TPV (time-position-velocity) and ATT (attitude).
Units are gpsd's: degrees, m/s, metres, ISO-8601 UTC time; `track` and `heading` are degrees
clockwise from true north, which is ours. Absent values are left out, as gpsd does.
"""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime, timedelta
from typing import Any

from gyrogate import __version__
from gyrogate.records import GpsFix, HeadingRecord

PROTO_MAJOR = 3
PROTO_MINOR = 14  # gpsd 3.2x; clients check only that the major version matches
RELEASE = f"gyrogate-{__version__}"
DRIVER = "gyrogate"

# TPV mode: 0 unknown, 1 no fix, 2 2D, 3 3D.
MODE_NO_FIX = 1
MODE_2D = 2
MODE_3D = 3
# ATT mag_st: gpsd passes the device's magnetometer status letter through; these are the
# letters of its compass drivers: N normal, M magnetometer unusable (calibration or
# disturbance), C the heading comes without the magnetometer (gyro and GPS only).
MAG_OK = "N"
MAG_DISTURBED = "M"


def iso_time(t_unix_s: float) -> str:
    """UTC ISO-8601 with milliseconds and Z, gpsd's "time" format."""
    ms = round(t_unix_s * 1000.0)
    t = datetime.fromtimestamp(ms // 1000, tz=UTC) + timedelta(milliseconds=ms % 1000)
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _finite(value: float | None) -> bool:
    return value is not None and math.isfinite(value)


def _put(obj: dict[str, Any], key: str, value: float | None, digits: int) -> None:
    if _finite(value):
        obj[key] = round(float(value), digits)  # type: ignore[arg-type]


def version() -> dict[str, Any]:
    return {
        "class": "VERSION",
        "release": RELEASE,
        "rev": RELEASE,
        "proto_major": PROTO_MAJOR,
        "proto_minor": PROTO_MINOR,
    }


def device(path: str, activated_unix_s: float | None = None, bps: int | None = None) -> dict:
    """One DEVICE object: `path` names the source (the GPS port, or "gyrogate")."""
    obj: dict[str, Any] = {"class": "DEVICE", "path": path, "driver": DRIVER}
    if activated_unix_s is not None:
        obj["activated"] = iso_time(activated_unix_s)
    obj["flags"] = 1  # SEEN_GPS
    if bps:
        obj["bps"] = bps
    return obj


def devices(paths: list[dict[str, Any]]) -> dict[str, Any]:
    return {"class": "DEVICES", "devices": paths}


def watch(enable: bool, json_on: bool = True, nmea: bool = False) -> dict[str, Any]:
    return {
        "class": "WATCH",
        "enable": enable,
        "json": json_on,
        "nmea": nmea,
        "raw": 0,
        "scaled": False,
        "timing": False,
        "split24": False,
        "pps": False,
    }


def error(message: str) -> dict[str, Any]:
    return {"class": "ERROR", "message": message}


def tpv(fix: GpsFix | None, device_path: str = DRIVER) -> dict[str, Any]:
    """TPV of a GPS fix: mode 3 with altitude, 2 without, 1 when the receiver has no fix."""
    obj: dict[str, Any] = {"class": "TPV", "device": device_path}
    if fix is None or not fix.valid or not (_finite(fix.lat_deg) and _finite(fix.lon_deg)):
        obj["mode"] = MODE_NO_FIX
        if fix is not None and _finite(fix.t_unix_s):
            obj["time"] = iso_time(fix.t_unix_s)
        return obj
    obj["mode"] = MODE_3D if _finite(fix.alt_m) else MODE_2D
    obj["time"] = iso_time(fix.t_unix_s)
    _put(obj, "lat", fix.lat_deg, 9)
    _put(obj, "lon", fix.lon_deg, 9)
    if obj["mode"] == MODE_3D:
        _put(obj, "altMSL", fix.alt_m, 3)
        _put(obj, "alt", fix.alt_m, 3)  # gpsd < 3.20 clients read alt
    _put(obj, "speed", fix.speed_mps, 3)
    _put(obj, "track", fix.course_deg % 360.0 if _finite(fix.course_deg) else None, 2)
    return obj


def att(record: HeadingRecord, device_path: str = DRIVER) -> dict[str, Any]:
    """ATT of a heading record: heading (true, deg), pitch and roll (deg), magnetometer status."""
    obj: dict[str, Any] = {"class": "ATT", "device": device_path, "time": iso_time(record.t_unix_s)}
    heading = record.heading_deg % 360.0 if _finite(record.heading_deg) else None
    _put(obj, "heading", heading, 2)
    _put(obj, "pitch", record.pitch_deg, 2)
    _put(obj, "roll", record.roll_deg, 2)
    obj["mag_st"] = MAG_OK if record.mag_ok else MAG_DISTURBED
    return obj


def encode(obj: dict[str, Any]) -> bytes:
    """One protocol line: compact JSON and a newline."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode() + b"\n"


def nmea_checksum(body: str) -> str:
    """The two-hex-digit XOR of the characters between $ and *."""
    value = 0
    for ch in body.encode("ascii"):
        value ^= ch
    return f"{value:02X}"


def hchdt(heading_deg: float, talker: str = "HC") -> bytes:
    """$HCHDT,<heading>,T*CS: true heading in degrees [0, 360), one decimal; gpsd reads it as
    the heading of an ATT. ValueError for a NaN or infinite heading (nothing to send)."""
    if not _finite(heading_deg):
        raise ValueError(f"heading {heading_deg!r} is not a number")
    value = round(heading_deg % 360.0, 1) % 360.0
    body = f"{talker}HDT,{value:.1f},T"
    return f"${body}*{nmea_checksum(body)}\r\n".encode("ascii")


def parse_command(line: str) -> tuple[str, dict[str, Any]]:
    """A client command ("?WATCH={...};", "?VERSION;", "?POLL;") as (name, arguments).
    ValueError for anything else."""
    text = line.strip()
    if not text.startswith("?"):
        raise ValueError(f"not a command: {text[:40]!r}")
    text = text[1:].rstrip(";").strip()
    name, sep, arg = text.partition("=")
    name = name.strip().upper()
    if not name.isalpha():
        raise ValueError(f"bad command name {name[:20]!r}")
    if not sep or not arg.strip():
        return name, {}
    try:
        args = json.loads(arg)
    except json.JSONDecodeError as exc:
        raise ValueError(f"bad JSON argument of ?{name}: {exc.msg}") from None
    if not isinstance(args, dict):
        raise ValueError(f"argument of ?{name} is not an object")
    return name, args
