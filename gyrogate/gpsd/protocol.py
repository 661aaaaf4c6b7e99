"""Encoders of the gpsd JSON protocol (the subset local navigation software uses) and of the
NMEA heading sentence $HCHDT. Pure functions: objects in, bytes or dicts out.

gpsd speaks newline-terminated JSON objects, each with a "class": VERSION (sent on connect),
DEVICES and WATCH (the answer to ?WATCH=...), TPV (time-position-velocity), SKY (satellites
and DOPs) and ATT (attitude). Units are gpsd's: degrees, m/s, metres, ISO-8601 UTC time;
`track` and `heading` are degrees clockwise from true north, which is ours. Absent values are
left out, as gpsd does. NMEA watchers get $GPRMC, $GPGGA and $HCHDT lines instead.

Error estimates follow gpsd's own model for receivers that report none (95 % confidence):
DOP times a user range error of 15 m horizontally (epx, epy), 23 m vertically (epv) and 19 m
for eph; `ept` 5 ms, the resolution of NMEA time; `eps` 0.2 m/s (the LEA-6S's 0.1 m/s at
50 %). Without a VDOP from the receiver, VDOP is taken as 1.5 x HDOP, and without a split of
HDOP, north and east share it equally.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from datetime import UTC, datetime, timedelta
from typing import Any, Protocol

from gyrogate import __version__
from gyrogate.drivers.gps import nmea_encode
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

H_UERE_95_M = 15.0
V_UERE_95_M = 23.0
P_UERE_95_M = 19.0
TIME_ERROR_95_S = 0.005
SPEED_ERROR_95_MPS = 0.2
VDOP_PER_HDOP = 1.5
MAX_CLIMB_GAP_S = 10.0  # a climb from fixes further apart than this is not reported


class SatelliteView(Protocol):
    prn: int
    elevation_deg: float
    azimuth_deg: float
    snr_dbhz: float
    used: bool


class SkyView(Protocol):
    """What SKY needs of the receiver's sky (gyrogate.drivers.gps.sky.GpsSky has it)."""

    satellites: Sequence[SatelliteView]
    pdop: float
    hdop: float
    vdop: float
    geoid_sep_m: float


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


def _has_fix(fix: GpsFix | None) -> bool:
    return fix is not None and fix.valid and _finite(fix.lat_deg) and _finite(fix.lon_deg)


def _hdop(fix: GpsFix, sky: SkyView | None) -> float:
    if _finite(fix.hdop):
        return fix.hdop
    return sky.hdop if sky is not None and _finite(sky.hdop) else math.nan


def _vdop(hdop: float, sky: SkyView | None) -> float:
    if sky is not None and _finite(sky.vdop):
        return sky.vdop
    return VDOP_PER_HDOP * hdop


def tpv(
    fix: GpsFix | None,
    device_path: str = DRIVER,
    *,
    sky: SkyView | None = None,
    previous: GpsFix | None = None,
) -> dict[str, Any]:
    """TPV of a GPS fix: mode 3 with altitude, 2 without, 1 when the receiver has no fix.

    sky: the receiver's DOPs and geoid separation (altHAE and geoidSep need the latter).
    previous: the fix before, for the climb rate.
    """
    obj: dict[str, Any] = {"class": "TPV", "device": device_path}
    if fix is None or not _has_fix(fix):
        obj["mode"] = MODE_NO_FIX
        if fix is not None and _finite(fix.t_unix_s):
            obj["time"] = iso_time(fix.t_unix_s)
        return obj
    three_d = _finite(fix.alt_m)
    obj["mode"] = MODE_3D if three_d else MODE_2D
    obj["time"] = iso_time(fix.t_unix_s)
    obj["ept"] = TIME_ERROR_95_S
    _put(obj, "lat", fix.lat_deg, 9)
    _put(obj, "lon", fix.lon_deg, 9)
    geoid_sep = sky.geoid_sep_m if sky is not None else math.nan
    if three_d:
        if _finite(geoid_sep):
            _put(obj, "altHAE", fix.alt_m + geoid_sep, 4)
        _put(obj, "altMSL", fix.alt_m, 4)
        _put(obj, "alt", fix.alt_m, 4)  # deprecated by gpsd 3.20; older clients read it
    hdop = _hdop(fix, sky)
    _put(obj, "epx", hdop / math.sqrt(2.0) * H_UERE_95_M, 3)
    _put(obj, "epy", hdop / math.sqrt(2.0) * H_UERE_95_M, 3)
    if three_d:
        _put(obj, "epv", _vdop(hdop, sky) * V_UERE_95_M, 3)
    _put(obj, "track", fix.course_deg % 360.0 if _finite(fix.course_deg) else None, 4)
    _put(obj, "speed", fix.speed_mps, 3)
    if three_d and previous is not None and _has_fix(previous) and _finite(previous.alt_m):
        dt_s = fix.t_unix_s - previous.t_unix_s
        if 0.0 < dt_s <= MAX_CLIMB_GAP_S:
            _put(obj, "climb", (fix.alt_m - previous.alt_m) / dt_s, 3)
    if _finite(fix.speed_mps):
        obj["eps"] = SPEED_ERROR_95_MPS
    if three_d:
        _put(obj, "geoidSep", geoid_sep, 3)
    _put(obj, "eph", hdop * P_UERE_95_M, 3)
    return obj


def sky(view: SkyView, t_unix_s: float | None = None, device_path: str = DRIVER) -> dict[str, Any]:
    """SKY: the satellites in view (PRN, elevation, azimuth, signal, used), DOPs, counts."""
    obj: dict[str, Any] = {"class": "SKY", "device": device_path}
    if t_unix_s is not None and _finite(t_unix_s):
        obj["time"] = iso_time(t_unix_s)
    _put(obj, "vdop", view.vdop, 2)
    _put(obj, "hdop", view.hdop, 2)
    _put(obj, "pdop", view.pdop, 2)
    sats = []
    for s in view.satellites:
        sat: dict[str, Any] = {"PRN": int(s.prn)}
        _put(sat, "el", s.elevation_deg, 1)
        _put(sat, "az", s.azimuth_deg, 1)
        sat["ss"] = round(float(s.snr_dbhz), 1) if _finite(s.snr_dbhz) else 0.0
        sat["used"] = bool(s.used)
        if 1 <= s.prn <= 32:
            sat["gnssid"], sat["svid"] = 0, int(s.prn)  # GPS
        sats.append(sat)
    obj["nSat"] = len(sats)
    obj["uSat"] = sum(1 for s in sats if s["used"])
    obj["satellites"] = sats
    return obj


def nmea(fix: GpsFix, sky_view: SkyView | None = None) -> list[bytes]:
    """$GPRMC and $GPGGA of a fix, as gpsd sends them to watchers that asked for NMEA."""
    fields = nmea_encode.fix_fields(fix)
    geoid_sep = sky_view.geoid_sep_m if sky_view is not None else math.nan
    bodies = (
        nmea_encode.rmc_body(fields),
        nmea_encode.gga_body(fields, fix.num_sats, _hdop(fix, sky_view), geoid_sep),
    )
    return [f"${b}*{nmea_checksum(b)}\r\n".encode("ascii") for b in bodies]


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
