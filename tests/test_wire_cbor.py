"""The CBOR batch of heading records: round trip within the quantisation, and no crash on
any bytes."""

from __future__ import annotations

import contextlib
import json
import math

import cbor2
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gyrogate.record_rules import RecordInvalid, check_record
from gyrogate.records import HeadingRecord
from gyrogate.wire_cbor import MAX_RECORDS, WireError, decode_batch, encode_batch

# The largest difference quantisation allows per field (half a step, and a rounding margin).
TOLERANCE = {
    "lat": 0.5e-7 + 1e-12,
    "lon": 0.5e-7 + 1e-12,
    "speed_mps": 0.005 + 1e-9,
    "cog_deg": 0.005 + 1e-9,
    "heading_deg": 0.005 + 1e-9,
    "heading_sigma_deg": 0.05 + 1e-9,
    "pitch_deg": 0.05 + 1e-9,
    "roll_deg": 0.05 + 1e-9,
}
BIAS_TOLERANCE = 0.0005 + 1e-9


def maybe(strategy):
    return st.one_of(st.just(math.nan), strategy)


def finite(lo, hi, exclude_max=False):
    return st.floats(lo, hi, allow_nan=False, exclude_max=exclude_max)


@st.composite
def records(draw, vehicle="car-001", method="fused"):
    n = draw(st.integers(1, 30))
    t = draw(st.floats(1.3e9, 4.0e9))
    seq = draw(st.integers(0, 2**40))
    out = []
    for _ in range(n):
        t += draw(st.floats(0.0, 4000.0))
        seq += draw(st.integers(1, 1000))
        fix = draw(st.booleans())
        nan = math.nan
        out.append(
            HeadingRecord(
                vehicle=vehicle,
                t_unix_s=t,
                lat_deg=draw(finite(-90, 90)) if fix else nan,
                lon_deg=draw(finite(-180, 180)) if fix else nan,
                speed_mps=draw(finite(0, 150)) if fix else nan,
                cog_deg=draw(finite(0, 360, True)) if fix else nan,
                heading_deg=draw(maybe(finite(0, 360, True))),
                heading_sigma_deg=draw(maybe(finite(0, 360))),
                pitch_deg=draw(maybe(finite(-90, 90))),
                roll_deg=draw(maybe(finite(-180, 180))),
                gyro_bias_dps=tuple(draw(maybe(finite(-500, 500))) for _ in range(3)),
                mag_ok=draw(st.booleans()),
                gps_ok=fix,
                method=method,
                seq=seq,
            )
        )
    return out


def angle_diff(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


def assert_close(decoded: dict, original: dict) -> None:
    assert decoded.keys() == original.keys()
    for key in ("v", "vehicle", "seq", "t", "mag_ok", "gps_ok", "method"):
        assert decoded[key] == original[key], key
    for key, tol in TOLERANCE.items():
        a, b = decoded[key], original[key]
        assert (a is None) == (b is None), key
        if a is not None:
            diff = angle_diff(a, b) if key in ("heading_deg", "cog_deg") else abs(a - b)
            assert diff <= tol, (key, a, b)
    for a, b in zip(decoded["gyro_bias_dps"], original["gyro_bias_dps"], strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            assert abs(a - b) <= BIAS_TOLERANCE


@settings(max_examples=100, deadline=None)
@given(records())
def test_round_trip_within_the_quantisation(recs):
    wires = [r.to_wire() for r in recs]
    data = encode_batch(wires)
    decoded = decode_batch(data)
    assert len(decoded) == len(wires)
    for d, w in zip(decoded, wires, strict=True):
        assert_close(d, w)
        check_record(d)  # what the fleet applies on ingest
        HeadingRecord.from_wire(d)
    # A decoded batch encodes to the same bytes: nothing is lost twice.
    assert encode_batch(decoded) == data


def typical(n=10):
    return [
        HeadingRecord(
            "car-001",
            1.75e9 + 7.3 * i,
            42.6977 + 2e-4 * i,
            23.3219 + 1e-4 * i,
            13.4,
            123.4,
            122.37 + i,
            0.21,
            1.2,
            -0.4,
            (0.012, -0.003, 0.1),
            True,
            True,
            "fused",
            seq=500 + i,
        ).to_wire()
        for i in range(n)
    ]


def test_a_typical_record_is_a_few_tens_of_bytes():
    wires = typical(10)
    data = encode_batch(wires)
    json_bytes = sum(len(json.dumps(w, separators=(",", ":"))) for w in wires)
    assert len(data) / 10 < 35
    assert len(data) * 8 < json_bytes


def test_heading_of_359_996_is_written_as_0():
    w = typical(1)[0] | {"heading_deg": 359.996}
    assert decode_batch(encode_batch([w]))[0]["heading_deg"] == 0.0


@pytest.mark.parametrize(
    "change, match",
    [
        ({"seq": None}, "seq"),
        ({"lat": 91.0}, "lat"),
        ({"lat": None}, "lat and lon"),
        ({"heading_deg": "north"}, "heading_deg"),
        ({"gyro_bias_dps": [0.0, 0.0]}, "gyro_bias_dps"),
        ({"t": "yesterday"}, "ISO-8601"),
        ({"v": 2}, "version"),
        ({"vehicle": ""}, "vehicle"),
    ],
)
def test_encode_refuses_what_it_cannot_carry(change, match):
    with pytest.raises(WireError, match=match):
        encode_batch([typical(1)[0] | change])


def test_encode_refuses_mixed_vehicles_and_empty_or_huge_batches():
    a, b = typical(2)
    with pytest.raises(WireError, match="one vehicle"):
        encode_batch([a, b | {"vehicle": "car-002"}])
    with pytest.raises(WireError, match="at least one"):
        encode_batch([])
    with pytest.raises(WireError, match="at most"):
        encode_batch(typical(1) * (MAX_RECORDS + 1))


GOOD = cbor2.loads(encode_batch(typical(3)))


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda b: b[:5], "6 items"),
        (lambda b: [2, *b[1:]], "version"),
        (lambda b: [True, *b[1:]], "version"),
        (lambda b: [*b[:3], 1.5, *b[4:]], "t0_ms"),
        (lambda b: [*b[:4], -1, b[5]], "seq0"),
        (lambda b: [*b[:5], []], "array of 1"),
        (lambda b: [*b[:5], [b[5][0][:12]]], "record 0"),
        (lambda b: [*b[:5], [[*b[5][0][:3], 36000, *b[5][0][4:]]]], "360"),
        (lambda b: [*b[:5], [[*b[5][0][:4], None, *b[5][0][5:]]]], "both null"),
        (lambda b: [*b[:5], [[*b[5][0][:4], 10**12, *b[5][0][5:]]]], "dlat"),
        (lambda b: [*b[:5], [[*b[5][0][:2], 2**20, *b[5][0][3:]]]], "sigma_flags"),
        (lambda b: [*b[:5], [[*b[5][0][:6], -1, *b[5][0][7:]]]], "speed_mps"),
        (lambda b: [*b[:5], [*b[5][:2], [10**20, *b[5][2][1:]]]], "record 2"),
    ],
)
def test_decode_refuses_malformed_batches(mutate, match):
    with pytest.raises(WireError, match=match):
        decode_batch(cbor2.dumps(mutate(GOOD)))


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"\xff",
        b"\x9f",
        b"\xa1\x01",
        b"\x5b" + b"\xff" * 8,  # a byte string of 2^64-1 bytes, announced
        b"\x9b\x00\x00\x00\xff\xff\xff\xff\xff",  # an array of 2^40 items, announced
        b"\x81" * 60_000 + b"\x00",  # nested arrays, deeper than any stack
        b"\xc6" * 60_000 + b"\x00",  # nested tags
        b"\xc4\x82\x1b\x7f\xff\xff\xff\xff\xff\xff\xff\x01",  # a decimal of exponent 2^63-1
        b"\x00" * 70_000,  # too long
    ],
)
def test_decode_refuses_what_is_not_a_batch(data):
    with pytest.raises(WireError):
        decode_batch(data)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=300))
def test_decode_never_crashes_on_any_bytes(data):
    with contextlib.suppress(WireError):
        decode_batch(data)


@settings(max_examples=150, deadline=None)
@given(records(), st.data())
def test_decode_never_crashes_on_a_corrupted_batch(recs, data):
    raw = bytearray(encode_batch([r.to_wire() for r in recs]))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(1, len(raw)))
    try:
        for r in decode_batch(bytes(raw[:cut])):
            check_record(r)
    except (WireError, RecordInvalid):  # the fleet's own rules may refuse a decoded record
        pass
