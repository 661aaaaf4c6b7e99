"""The validator of incoming records: every reason, property tests, the committed fuzz corpus."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gyrogate.fleet.rejects import RejectCounter
from gyrogate.fleet.schema import (
    NUMBER_RANGES,
    REASONS,
    REQUIRED,
    Limits,
    Reject,
    row_to_wire,
    validate_batch,
    validate_status,
)
from gyrogate.records import HeadingRecord

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_records import batch, wire

NOW = 1_800_000_000.0  # 2027-01-15
FUZZ = Path(__file__).parent / "data" / "fleet_fuzz"


def check(records, vehicle="car-001", **kw):
    payload = records if isinstance(records, bytes | str) else batch(records)
    return validate_batch(payload, vehicle, clock=lambda: NOW, **kw)


def reasons(result) -> list[str]:
    return [r.reason for r in result.rejects]


def test_valid_batch_becomes_rows_that_round_trip():
    recs = [wire(seq=i, t_s=NOW - 10 + i) for i in range(5)]
    result = check(recs)
    assert result.rejects == []
    assert [r["seq"] for r in result.rows] == list(range(5))
    assert result.rows[0]["t"] == pytest.approx(NOW - 10, abs=1e-3)
    assert result.rows[0]["gyro_bias_y_dps"] == pytest.approx(-0.02)
    # Back to the wire form: identical to what the gateway sent.
    assert [row_to_wire(r) for r in result.rows] == recs
    assert HeadingRecord.from_wire(row_to_wire(result.rows[2])).seq == 2


def test_envelopes_object_and_lone_record():
    recs = [wire(seq=i, t_s=NOW) for i in range(3)]
    assert len(check(json.dumps({"records": recs})).rows) == 3
    assert len(check(json.dumps(recs[0])).rows) == 1
    assert reasons(check(b"42")) == ["bad_envelope"]
    assert reasons(check(b'"x"')) == ["bad_envelope"]
    assert check(b"[]").rows == [] and check(b"[]").rejects == []


def test_nulls_are_allowed_where_a_value_may_be_missing():
    rec = wire(t_s=NOW, lat=None, lon=None, heading_deg=None, gyro_bias_dps=[None, 0.1, None])
    (row,) = check([rec]).rows
    assert row["lat"] is None and row["heading_deg"] is None and row["gyro_bias_x_dps"] is None


@pytest.mark.parametrize("key", REQUIRED)
def test_each_missing_field(key):
    rec = wire(t_s=NOW)
    del rec[key]
    result = check([rec])
    assert reasons(result) == ["missing_field"] and key in result.rejects[0].detail


@pytest.mark.parametrize(
    "fields",
    [
        {"lat": "48.1"},
        {"speed_mps": True},
        {"seq": 1.0},
        {"seq": "1"},
        {"seq": False},
        {"v": "1"},
        {"vehicle": 7},
        {"t": 1_800_000_000},
        {"mag_ok": 1},
        {"gps_ok": None},
        {"method": 3},
        {"gyro_bias_dps": [0, 0]},
        {"gyro_bias_dps": {"x": 0}},
        {"gyro_bias_dps": [0, "0", 0]},
    ],
)
def test_wrong_types(fields):
    assert reasons(check([wire(t_s=NOW, **fields)])) == ["wrong_type"]


@pytest.mark.parametrize(
    ("key", "bad", "good"),
    [
        ("lat", 90.0001, 90.0),
        ("lat", -90.5, -90.0),
        ("lon", 180.01, -180.0),
        ("heading_deg", 360.0, 359.999),
        ("heading_deg", -0.001, 0.0),
        ("cog_deg", 360.0, 0.0),
        ("heading_sigma_deg", -0.01, 0.0),
        ("speed_mps", -0.1, 0.0),
        ("seq", -1, 0),
        ("seq", 2**63, 2**63 - 1),
        ("pitch_deg", 91.0, 90.0),
        ("gyro_bias_dps", [0, 0, 501.0], [0, 0, 499.0]),
        ("method", "Fused!", "fused_v2"),
    ],
)
def test_out_of_range_with_its_boundary(key, bad, good):
    assert reasons(check([wire(t_s=NOW, **{key: bad})])) == ["out_of_range"]
    assert check([wire(t_s=NOW, **{key: good})]).rejects == []


@pytest.mark.parametrize(
    ("t", "ok"),
    [
        ("2027-01-15T08:00:00.000Z", True),
        ("2027-01-15T08:00:00+00:00", True),
        ("2027-01-15T08:00:00", False),  # no zone: not UTC for sure
        ("2027-01-15T10:00:00+02:00", False),  # an offset: rejected, the wire is UTC
        ("2009-12-31T23:59:59Z", False),
        ("yesterday", False),
        ("2027-13-01T00:00:00Z", False),
        ("x" * 100, False),
    ],
)
def test_time(t, ok):
    result = check([wire(t_s=NOW, t=t)])
    assert (result.rejects == []) == ok
    if not ok:
        assert reasons(result) == ["bad_time"]


def test_time_in_the_future_beyond_the_limit():
    assert check([wire(t_s=NOW + 500)]).rejects == []
    assert reasons(check([wire(t_s=NOW + 700)])) == ["bad_time"]
    assert check([wire(t_s=NOW + 700)], limits=Limits(max_future_s=1000)).rejects == []


def test_version_and_vehicle():
    assert reasons(check([wire(t_s=NOW, v=2)])) == ["unknown_version"]
    assert reasons(check([wire(vehicle="car-002", t_s=NOW)])) == ["vehicle_mismatch"]
    assert check([wire(vehicle="car-002", t_s=NOW)], vehicle=None).rejects == []
    for bad in ("car/1", "car+", "#", "", "x" * 65, "-lead"):
        assert reasons(check([wire(vehicle=bad, t_s=NOW)], vehicle=None)) == ["bad_vehicle"]


def test_whole_payload_rejects():
    big = batch([wire(seq=i, t_s=NOW) for i in range(10)])
    assert reasons(check(big, limits=Limits(max_payload_bytes=len(big) - 1))) == ["oversize"]
    assert check(big, limits=Limits(max_payload_bytes=len(big))).rejects == []
    assert reasons(check(big, limits=Limits(max_records=9))) == ["too_many_records"]
    assert reasons(check(b'[{"v":NaN}]')) == ["bad_json"]
    assert reasons(check(b"[1,")) == ["bad_json"]
    assert reasons(check(b"\xff\xfe\x00")) == ["bad_json"]
    assert reasons(check(b"[" * 100_000)) == ["bad_json"]
    assert all(r.index is None for r in check(b"[1,").rejects)


def test_a_bad_record_does_not_spoil_its_batch():
    recs = [wire(seq=0, t_s=NOW), wire(seq=1, t_s=NOW, lat=91), 5, wire(seq=3, t_s=NOW)]
    result = check(recs)
    assert [r["seq"] for r in result.rows] == [0, 3]
    assert [(r.index, r.reason) for r in result.rejects] == [
        (1, "out_of_range"),
        (2, "not_an_object"),
    ]


# --- property tests -------------------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=20,
)


def assert_rows_sane(result):
    for row in result.rows:
        assert row["seq"] >= 0 and isinstance(row["seq"], int)
        for key, (lo, hi, incl) in NUMBER_RANGES.items():
            v = row[key]
            assert v is None or (lo <= v <= hi and (incl or v < hi)), (key, v)
        assert row["t"] <= NOW + Limits().max_future_s
    for r in result.rejects:
        assert r.reason in REASONS


@given(st.binary(max_size=300))
def test_any_bytes_never_raise(data):
    assert_rows_sane(check(data))


@given(json_values)
def test_any_json_never_raises(doc):
    assert_rows_sane(check(json.dumps(doc)))


record_fields = {
    "lat": st.floats(-100, 100),
    "lon": st.floats(-200, 200),
    "speed_mps": st.floats(-10, 200),
    "heading_deg": st.floats(-10, 370),
    "heading_sigma_deg": st.floats(-1, 400),
    "seq": st.integers(-5, 2**64),
    "mag_ok": st.booleans() | st.integers(0, 1),
}


@given(st.fixed_dictionaries({}, optional=record_fields))
@settings(max_examples=300)
def test_mutated_records_accepted_exactly_when_in_range(fields):
    result = check([wire(t_s=NOW, **fields)])
    assert_rows_sane(result)
    expect_ok = all(
        (k == "seq" and 0 <= v < 2**63)
        or (k == "mag_ok" and isinstance(v, bool))
        or (
            k in NUMBER_RANGES
            and NUMBER_RANGES[k][0] <= v <= NUMBER_RANGES[k][1]
            and (NUMBER_RANGES[k][2] or v < NUMBER_RANGES[k][1])
        )
        for k, v in fields.items()
    )
    assert (len(result.rows) == 1) == expect_ok, result.rejects
    if expect_ok:
        for k, v in fields.items():
            assert result.rows[0][k] == v


@given(st.floats(0, 360, exclude_max=True), st.integers(0, 2**40), st.floats(1.3e9, 1.8e9))
def test_valid_values_round_trip(heading, seq, t_s):
    rec = wire(seq=seq, t_s=t_s, heading_deg=heading)
    (row,) = check([rec]).rows
    assert row["heading_deg"] == heading and row["seq"] == seq
    assert row_to_wire(row) == rec
    assert math.isclose(row["t"], round(t_s * 1000) / 1000, abs_tol=1e-6)


# --- fuzz corpus ----------------------------------------------------------------------------

CORPUS = sorted(FUZZ.glob("*.json"))


def test_corpus_is_there():
    assert len(CORPUS) >= 20


@pytest.mark.parametrize("path", CORPUS, ids=lambda p: p.stem)
def test_fuzz_corpus(path):
    """<accept-N|reason>__name.json: the expected outcome is in the file name."""
    expected = path.stem.split("__")[0]
    result = validate_batch(path.read_bytes(), "car-001", clock=lambda: NOW)
    assert_rows_sane(result)
    if expected.startswith("accept-"):
        assert result.rejects == [] and len(result.rows) == int(expected.split("-")[1])
    else:
        assert result.rows == [] and {r.reason for r in result.rejects} == {expected}


# --- counting and logging -------------------------------------------------------------------


def test_reject_counter_logs_once_per_reason_vehicle_and_interval():
    now = [0.0]
    counter = RejectCounter(log_interval_s=60.0, clock=lambda: now[0])
    flood = [Reject("out_of_range", "lat")] * 1000
    counter.add(flood, "car-001", "mqtt")
    counter.add(flood, "car-002", "mqtt")
    counter.add([Reject("bad_json", "x")], "car-001", "mqtt")
    assert counter.log_lines == 3
    now[0] = 59.0
    counter.add(flood, "car-001", "mqtt")
    assert counter.log_lines == 3
    now[0] = 60.0
    counter.add(flood, "car-001", "mqtt")
    assert counter.log_lines == 4
    assert counter.totals == {"out_of_range": 4000, "bad_json": 1}
    drained = counter.drain()
    assert drained[("out_of_range", "car-001")] == 3000 and counter.drain() == {}
    counter.restore(drained)
    assert counter.drain() == drained


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        ({"v": 1, "vehicle": "car-001", "online": True, "t_unix_s": NOW - 1}, (True, NOW - 1)),
        ({"v": 1, "vehicle": "car-001", "online": False, "t_unix_s": NOW}, (False, NOW)),
        ({"v": 1, "vehicle": "car-002", "online": True, "t_unix_s": NOW}, "vehicle_mismatch"),
        ({"v": 2, "vehicle": "car-001", "online": True, "t_unix_s": NOW}, "unknown_version"),
        ({"v": 1, "vehicle": "car-001", "online": 1, "t_unix_s": NOW}, "wrong_type"),
        ({"v": 1, "vehicle": "car-001", "online": True, "t_unix_s": "now"}, "wrong_type"),
        ({"v": 1, "vehicle": "car-001", "online": True, "t_unix_s": NOW + 9999}, "bad_time"),
        ([1], "not_an_object"),
    ],
)
def test_status_messages(payload, expected):
    got = validate_status(json.dumps(payload), "car-001", clock=lambda: NOW)
    assert got == expected if isinstance(expected, tuple) else got.reason == expected


@given(st.binary(max_size=200))
def test_status_never_raises(data):
    got = validate_status(data, "car-001", clock=lambda: NOW)
    assert isinstance(got, tuple) or got.reason in REASONS


LONG_ID = "x" * 70
XSS = "<img src=x onerror=alert(1)>"


@pytest.mark.parametrize(
    ("payload", "topic_vehicle"),
    [
        # A topic level too long for the vehicle column, named alike in the status.
        ({"v": 1, "vehicle": LONG_ID, "online": True, "t_unix_s": NOW}, LONG_ID),
        ({"v": 1, "vehicle": XSS, "online": True, "t_unix_s": NOW}, XSS),
        ({"v": 1, "vehicle": 17, "online": True, "t_unix_s": NOW}, "car-001"),
    ],
)
def test_status_vehicle_follows_the_record_rule(payload, topic_vehicle):
    got = validate_status(json.dumps(payload), topic_vehicle, clock=lambda: NOW)
    assert isinstance(got, Reject) and got.reason == "bad_vehicle"


def test_a_topic_naming_no_valid_vehicle_rejects_the_whole_batch():
    payload = batch([wire(LONG_ID, seq=1, t_s=NOW)])
    result = validate_batch(payload, LONG_ID, clock=lambda: NOW)
    assert result.rows == []
    assert [(r.reason, r.index) for r in result.rejects] == [("bad_vehicle", None)]


def test_a_huge_integer_rejects_its_record_only():
    # 10**400 is valid JSON but beyond any double: float() raises OverflowError.
    recs = [wire(seq=1, t_s=NOW), wire(seq=2, t_s=NOW), wire(seq=3, t_s=NOW)]
    text = batch(recs).decode().replace('"lat":48.13701', '"lat":1' + "0" * 400, 1)
    assert "0" * 400 in text
    result = validate_batch(text, "car-001", clock=lambda: NOW)
    assert [r["seq"] for r in result.rows] == [2, 3]
    assert [(r.reason, r.index) for r in result.rejects] == [("out_of_range", 0)]
