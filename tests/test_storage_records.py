"""HeadingRecord: the JSON wire form of docs/design.md, as stored and as sent."""

import json
import math

from hypothesis import example, given
from hypothesis import strategies as st

from gyrogate.records import HeadingRecord

finite = st.floats(-1e6, 1e6, allow_nan=False)
maybe = st.one_of(finite, st.just(float("nan")))


@example(t=1.0009, values=[0.0] * 11, flags=(True, True), seq=1)
@given(
    t=st.floats(0, 4e9),
    values=st.lists(maybe, min_size=11, max_size=11),
    flags=st.tuples(st.booleans(), st.booleans()),
    seq=st.integers(1, 2**53),
)
def test_wire_round_trip(t, values, flags, seq):
    rec = HeadingRecord("car-001", t, *values[:8], tuple(values[8:]), *flags, "fused", seq=seq)
    wire = json.loads(json.dumps(rec.to_wire(), allow_nan=False))  # strict JSON: no NaN
    back = HeadingRecord.from_wire(wire)
    assert abs(back.t_unix_s - t) <= 0.0005 + 1e-6  # ISO time to the nearest millisecond
    for a, b in zip(
        (*values[:8], *values[8:]),
        (
            back.lat_deg,
            back.lon_deg,
            back.speed_mps,
            back.cog_deg,
            back.heading_deg,
            back.heading_sigma_deg,
            back.pitch_deg,
            back.roll_deg,
            *back.gyro_bias_dps,
        ),
        strict=True,
    ):
        assert (math.isnan(a) and math.isnan(b)) or a == b
    assert (back.vehicle, back.seq, back.mag_ok, back.gps_ok, back.method, back.v) == (
        "car-001",
        seq,
        *flags,
        "fused",
        1,
    )


def test_wire_keys_and_time_format():
    rec = HeadingRecord(
        "car-001", 1765000000.25, 48.1, 11.5, 12.0, 90.0, 91.5, 0.7, -1.0, 0.5,
        (0.01, -0.02, 0.003), True, False, "paper", seq=42,
    )  # fmt: skip
    wire = rec.to_wire()
    assert list(wire) == [
        "v", "vehicle", "seq", "t", "lat", "lon", "speed_mps", "cog_deg", "heading_deg",
        "heading_sigma_deg", "pitch_deg", "roll_deg", "gyro_bias_dps", "mag_ok", "gps_ok",
        "method",
    ]  # fmt: skip
    assert wire["t"] == "2025-12-06T05:46:40.250Z"
    assert rec.key == ("car-001", 42)
