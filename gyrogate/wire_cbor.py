"""The compact binary batch of heading records: CBOR, quantised integers, deltas.

One batch carries several records of one vehicle and one method, ~33 bytes each instead of
~400 bytes of JSON. docs/wire.md is the specification (fields, types, units) for a decoder
written elsewhere; in short:

    batch  = [version, vehicle, method, t0_ms, seq0, [record, ...]]
    record = [dt_ms, dseq, sigma_flags, heading_cdeg, dlat_e7, dlon_e7, speed_cmps,
              cog_cdeg, pitch_ddeg, roll_ddeg, bias_x_mdps, bias_y_mdps, bias_z_mdps]

Times, sequence numbers and positions are deltas from the previous record (the first record's
from t0_ms, seq0 and zero: its position is absolute); a value with none (no fix, no estimate)
is CBOR null. Every number is a CBOR integer, so each one costs 1 to 5 bytes.

`encode_batch(wire_records)` takes the JSON objects of `HeadingRecord.to_wire()` and
`decode_batch(data)` gives them back, equal to the originals within the quantisation (the
table in docs/wire.md). Pure: bytes in, bytes out; decoding any bytes either returns records
or raises WireError with the reason, never anything else.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta
from typing import Any

import cbor2

from gyrogate.errors import GyrogateError
from gyrogate.records import HEADING_RECORD_VERSION

BATCH_VERSION = 1
MAX_BATCH_BYTES = 65_536
MAX_RECORDS = 1_000
RECORD_FIELDS = 13
# Unix ms of 0001-01-01 .. 9999-12-31T23:59:59.999Z: what an ISO-8601 time can say.
T_MIN_MS = -62_135_596_800_000
T_MAX_MS = 253_402_300_799_999
SEQ_MAX = 2**63 - 1
GPS_OK, MAG_OK = 1, 2  # bits of sigma_flags; sigma (0.1 deg) + 1 above them, 0: no sigma
TEXT_MAX = 64
SIGMA_FLAGS_MAX = ((360 * 10 + 1) << 2) | 3

# (wire key, scale: wire value = integer / scale, lo, hi) of each plain quantised field.
SCALED = {
    "heading_deg": (100, 0.0, 360.0),
    "speed_mps": (100, 0.0, 150.0),
    "cog_deg": (100, 0.0, 360.0),
    "pitch_deg": (10, -90.0, 90.0),
    "roll_deg": (10, -180.0, 180.0),
}
BIAS_SCALE = 1000
BIAS_MAX_DPS = 500.0
SIGMA_SCALE = 10
SIGMA_MAX_DEG = 360.0
POSITION_SCALE = 10_000_000


class WireError(GyrogateError, ValueError):
    """A batch that cannot be encoded or decoded, with the reason."""


def _ms_to_iso(ms: int) -> str:
    t = datetime(1970, 1, 1, tzinfo=UTC) + timedelta(milliseconds=ms)
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _iso_to_ms(text: Any) -> int:
    if not isinstance(text, str):
        raise WireError(f"t must be a string, got {type(text).__name__}")
    try:
        t = datetime.fromisoformat(text[:-1] + "+00:00" if text.endswith("Z") else text)
    except ValueError:
        raise WireError(f"t={text!r} is not ISO-8601") from None
    if t.tzinfo is None:
        raise WireError(f"t={text!r} has no time zone")
    delta = t - datetime(1970, 1, 1, tzinfo=UTC)
    return (delta.days * 86_400 + delta.seconds) * 1000 + round(delta.microseconds / 1000)


def _q(value: Any, scale: int, key: str, lo: float, hi: float) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise WireError(f"{key} must be a finite number or null, got {value!r}")
    if not lo <= value <= hi:
        raise WireError(f"{key}={value} not in [{lo}, {hi}]")
    return round(value * scale)


def _encode_record(r: dict, prev: dict) -> list:
    seq = r.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= SEQ_MAX:
        raise WireError(f"seq must be an integer 0..2^63-1, got {seq!r}")
    t_ms = _iso_to_ms(r["t"])
    if not T_MIN_MS <= t_ms <= T_MAX_MS:
        raise WireError(f"t={r['t']!r} out of range")
    flags = (GPS_OK if r["gps_ok"] else 0) | (MAG_OK if r["mag_ok"] else 0)
    sigma = _q(r["heading_sigma_deg"], SIGMA_SCALE, "heading_sigma_deg", 0.0, SIGMA_MAX_DEG)
    sigma_flags = ((0 if sigma is None else sigma + 1) << 2) | flags
    out: list[Any] = [t_ms - prev["t_ms"], seq - prev["seq"], sigma_flags]
    for key in ("heading_deg",):
        scale, lo, hi = SCALED[key]
        q = _q(r[key], scale, key, lo, hi)
        out.append(None if q is None else q % (360 * scale))
    lat = _q(r["lat"], POSITION_SCALE, "lat", -90.0, 90.0)
    lon = _q(r["lon"], POSITION_SCALE, "lon", -180.0, 180.0)
    if (lat is None) != (lon is None):
        raise WireError("lat and lon must be both null or both numbers")
    if lat is None:
        out += [None, None]
    else:
        out += [lat - prev["lat"], lon - prev["lon"]]
        prev["lat"], prev["lon"] = lat, lon
    for key in ("speed_mps", "cog_deg", "pitch_deg", "roll_deg"):
        scale, lo, hi = SCALED[key]
        q = _q(r[key], scale, key, lo, hi)
        if key == "cog_deg" and q is not None:
            q %= 360 * scale
        out.append(q)
    bias = r["gyro_bias_dps"]
    if not isinstance(bias, list | tuple) or len(bias) != 3:
        raise WireError(f"gyro_bias_dps must be a list of 3, got {bias!r}")
    out += [_q(b, BIAS_SCALE, "gyro_bias_dps", -BIAS_MAX_DPS, BIAS_MAX_DPS) for b in bias]
    prev["t_ms"], prev["seq"] = t_ms, seq
    return out


def encode_batch(records: list[dict]) -> bytes:
    """One batch from the wire objects (HeadingRecord.to_wire()) of one vehicle and method,
    in the order given (seq and time may go either way; deltas are signed)."""
    if not records:
        raise WireError("a batch holds at least one record")
    if len(records) > MAX_RECORDS:
        raise WireError(f"a batch holds at most {MAX_RECORDS} records, got {len(records)}")
    first = records[0]
    vehicle, method = first["vehicle"], first["method"]
    for key, value in (("vehicle", vehicle), ("method", method)):
        if not isinstance(value, str) or not 0 < len(value) <= TEXT_MAX:
            raise WireError(f"{key} must be a string of 1..{TEXT_MAX} characters")
    try:
        prev = {"t_ms": _iso_to_ms(first["t"]), "seq": first["seq"], "lat": 0, "lon": 0}
        if isinstance(prev["seq"], bool) or not isinstance(prev["seq"], int):
            raise WireError(f"seq must be an integer, got {prev['seq']!r}")
        t0_ms, seq0 = prev["t_ms"], prev["seq"]
        rows = []
        for i, r in enumerate(records):
            if r.get("v", HEADING_RECORD_VERSION) != HEADING_RECORD_VERSION:
                raise WireError(f"record version {r.get('v')!r} is not {HEADING_RECORD_VERSION}")
            if r["vehicle"] != vehicle or r["method"] != method:
                raise WireError("a batch holds records of one vehicle and one method")
            try:
                rows.append(_encode_record(r, prev))
            except WireError as exc:
                raise WireError(f"record {i}: {exc}") from None
    except KeyError as exc:
        raise WireError(f"a record lacks {exc.args[0]!r}") from None
    data = cbor2.dumps([BATCH_VERSION, vehicle, method, t0_ms, seq0, rows])
    if len(data) > MAX_BATCH_BYTES:
        raise WireError(f"batch of {len(data)} bytes exceeds {MAX_BATCH_BYTES}")
    return data


def _int(value: Any, what: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(f"{what} must be an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise WireError(f"{what}={value} not in [{lo}, {hi}]")
    return value


def _int_or_none(value: Any, what: str, lo: int, hi: int) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(f"{what} must be an integer or null, got {type(value).__name__}")
    return _int(value, what, lo, hi)


def _scaled(value: Any, key: str) -> float | None:
    scale, lo, hi = SCALED[key]
    q = _int_or_none(value, key, round(lo * scale), round(hi * scale))
    return None if q is None else q / scale


def _decode_record(row: Any, i: int, prev: dict, head: tuple) -> dict:
    vehicle, method = head
    if not isinstance(row, list) or len(row) != RECORD_FIELDS:
        raise WireError(f"record {i}: not an array of {RECORD_FIELDS} items")
    t_ms = prev["t_ms"] + _int(row[0], "dt_ms", -(T_MAX_MS - T_MIN_MS), T_MAX_MS - T_MIN_MS)
    seq = prev["seq"] + _int(row[1], "dseq", -SEQ_MAX, SEQ_MAX)
    if not T_MIN_MS <= t_ms <= T_MAX_MS:
        raise WireError(f"record {i}: time {t_ms} ms out of range")
    if not 0 <= seq <= SEQ_MAX:
        raise WireError(f"record {i}: seq {seq} out of range")
    sigma_flags = _int(row[2], "sigma_flags", 0, SIGMA_FLAGS_MAX)
    sigma_q = sigma_flags >> 2
    heading = _scaled(row[3], "heading_deg")
    if heading == 360.0:
        raise WireError(f"record {i}: heading_cdeg=36000 (360 deg is written 0)")
    if (row[4] is None) != (row[5] is None):
        raise WireError(f"record {i}: dlat and dlon must be both null or both integers")
    if row[4] is None:
        lat = lon = None
    else:
        span = 360 * POSITION_SCALE
        lat_q = prev["lat"] + _int(row[4], "dlat_e7", -span, span)
        lon_q = prev["lon"] + _int(row[5], "dlon_e7", -span, span)
        lat_q = _int(lat_q, "lat_e7", -90 * POSITION_SCALE, 90 * POSITION_SCALE)
        lon_q = _int(lon_q, "lon_e7", -180 * POSITION_SCALE, 180 * POSITION_SCALE)
        prev["lat"], prev["lon"] = lat_q, lon_q
        lat, lon = lat_q / POSITION_SCALE, lon_q / POSITION_SCALE
    cog = _scaled(row[7], "cog_deg")
    if cog == 360.0:
        raise WireError(f"record {i}: cog_cdeg=36000 (360 deg is written 0)")
    bias_lim = round(BIAS_MAX_DPS * BIAS_SCALE)
    bias = [_int_or_none(b, "bias_mdps", -bias_lim, bias_lim) for b in row[10:13]]
    prev["t_ms"], prev["seq"] = t_ms, seq
    return {
        "v": HEADING_RECORD_VERSION,
        "vehicle": vehicle,
        "seq": seq,
        "t": _ms_to_iso(t_ms),
        "lat": lat,
        "lon": lon,
        "speed_mps": _scaled(row[6], "speed_mps"),
        "cog_deg": cog,
        "heading_deg": heading,
        "heading_sigma_deg": None if sigma_q == 0 else (sigma_q - 1) / SIGMA_SCALE,
        "pitch_deg": _scaled(row[8], "pitch_deg"),
        "roll_deg": _scaled(row[9], "roll_deg"),
        "gyro_bias_dps": [None if b is None else b / BIAS_SCALE for b in bias],
        "mag_ok": bool(sigma_flags & MAG_OK),
        "gps_ok": bool(sigma_flags & GPS_OK),
        "method": method,
    }


def decode_batch(data: bytes) -> list[dict]:
    """The wire objects of a batch (as HeadingRecord.to_wire() gives them), or WireError."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"a batch is bytes, got {type(data).__name__}")
    if len(data) > MAX_BATCH_BYTES:
        raise WireError(f"batch of {len(data)} bytes exceeds {MAX_BATCH_BYTES}")
    try:
        obj = cbor2.loads(bytes(data))
    except Exception as exc:  # any malformed CBOR: cbor2 raises several kinds
        raise WireError(f"not CBOR: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, list) or len(obj) != 6:
        raise WireError("a batch is an array of 6 items")
    version, vehicle, method, t0_ms, seq0, rows = obj
    if isinstance(version, bool) or version != BATCH_VERSION or not isinstance(version, int):
        raise WireError(f"unknown batch version {version!r} (this decoder reads {BATCH_VERSION})")
    for key, value in (("vehicle", vehicle), ("method", method)):
        if not isinstance(value, str) or not 0 < len(value) <= TEXT_MAX:
            raise WireError(f"{key} must be a string of 1..{TEXT_MAX} characters")
    t0_ms = _int(t0_ms, "t0_ms", T_MIN_MS, T_MAX_MS)
    seq0 = _int(seq0, "seq0", 0, SEQ_MAX)
    if not isinstance(rows, list) or not 0 < len(rows) <= MAX_RECORDS:
        raise WireError(f"the records are an array of 1..{MAX_RECORDS} items")
    prev = {"t_ms": t0_ms, "seq": seq0, "lat": 0, "lon": 0}
    out = []
    for i, row in enumerate(rows):
        try:
            out.append(_decode_record(row, i, prev, (vehicle, method)))
        except WireError as exc:
            text = str(exc)
            raise WireError(text if text.startswith("record ") else f"record {i}: {text}") from None
    return out
