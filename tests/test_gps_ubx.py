"""UBX codec of the GPS driver: frames, commands, ACKs, the mixed NMEA/UBX stream (no I/O)."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gyrogate.drivers.gps import ubx
from gyrogate.drivers.gps.nmea import NmeaDecoder

GGA = "$GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,*5B"
# docs/devices.md: CFG-RATE for 5 Hz.
CFG_RATE_5HZ = bytes.fromhex("B5 62 06 08 06 00 C8 00 01 00 01 00 DE 6A")


def fletcher(body: bytes) -> bytes:
    """Independent reference of the UBX checksum (u-blox receiver description)."""
    a = b = 0
    for x in body:
        a = (a + x) % 256
        b = (b + a) % 256
    return bytes((a, b))


def test_cfg_rate_5hz_matches_reference_bytes() -> None:
    assert ubx.cfg_rate(5.0) == CFG_RATE_5HZ
    assert ubx.ubx_checksum(CFG_RATE_5HZ[2:-2]) == b"\xde\x6a"


@pytest.mark.parametrize(("rate_hz", "meas_ms"), [(1.0, 1000), (2.0, 500), (4.0, 250), (5.0, 200)])
def test_cfg_rate_period(rate_hz: float, meas_ms: int) -> None:
    frame = ubx.parse_frame(ubx.cfg_rate(rate_hz))
    assert (frame.msg_class, frame.msg_id) == (0x06, 0x08)
    assert struct.unpack("<HHH", frame.payload) == (meas_ms, 1, 1)


@pytest.mark.parametrize("rate_hz", [0.0, -1.0, 5.5, 10.0])
def test_cfg_rate_rejects_rates_the_ublox6_cannot_do(rate_hz: float) -> None:
    with pytest.raises(ValueError):
        ubx.cfg_rate(rate_hz)


def test_cfg_prt_carries_baud_and_8n1() -> None:
    raw = ubx.cfg_prt_uart(115200)
    assert raw[-2:] == fletcher(raw[2:-2])
    frame = ubx.parse_frame(raw)
    assert (frame.msg_class, frame.msg_id, len(frame.payload)) == (0x06, 0x00, 20)
    port_id, _, _, mode, baud, in_proto, out_proto = struct.unpack_from("<BBHIIHH", frame.payload)
    assert (port_id, baud, mode) == (1, 115200, 0x08C0)
    assert in_proto == out_proto == 0x03


def test_cfg_msg_short_form_for_this_port() -> None:
    frame = ubx.parse_frame(ubx.cfg_msg("gsv", 0))
    assert (frame.msg_class, frame.msg_id, frame.payload) == (0x06, 0x01, b"\xf0\x03\x00")
    with pytest.raises(ValueError):
        ubx.cfg_msg("XYZ", 1)


def test_cfg_cfg_save() -> None:
    frame = ubx.parse_frame(ubx.cfg_cfg_save())
    assert (frame.msg_class, frame.msg_id) == (0x06, 0x09)
    assert len(frame.payload) == 13


def test_ack_parsing() -> None:
    ack = ubx.parse_ack(ubx.parse_frame(ubx.ack_bytes(True, 0x06, 0x08)))
    nak = ubx.parse_ack(ubx.parse_frame(ubx.ack_bytes(False, 0x06, 0x01)))
    assert ack == ubx.Ack(True, 0x06, 0x08)
    assert nak == ubx.Ack(False, 0x06, 0x01)
    assert ubx.ack_bytes(True, 0x06, 0x08) == bytes.fromhex("B5 62 05 01 02 00 06 08 16 3F")
    assert ubx.parse_ack(ubx.UbxFrame(0x05, 0x01, b"\x06")) is None
    assert ubx.parse_ack(ubx.parse_frame(CFG_RATE_5HZ)) is None


def test_parse_frame_rejects_damage() -> None:
    with pytest.raises(ubx.UbxError):
        ubx.parse_frame(CFG_RATE_5HZ[:-1] + b"\x00")
    with pytest.raises(ubx.UbxError):
        ubx.parse_frame(CFG_RATE_5HZ[:-3])
    with pytest.raises(ubx.UbxError):
        ubx.parse_frame(b"\xb5\x63" + CFG_RATE_5HZ[2:])


def test_mixed_stream_in_order_and_in_pieces() -> None:
    ack = ubx.ack_bytes(True, 0x06, 0x08)
    stream = (GGA + "\r\n").encode() + ack + (GGA + "\r\n").encode() + ack
    for step in (1, 3, 7, len(stream)):
        framer = ubx.MixedStreamFramer()
        items = [x for i in range(0, len(stream), step) for x in framer.feed(stream[i : i + step])]
        assert [type(x).__name__ for x in items] == ["str", "UbxFrame", "str", "UbxFrame"]
        assert items[0] == GGA and items[1] == ubx.UbxFrame(0x05, 0x01, b"\x06\x08")
        assert framer.nmea.stats.garbage_bytes == 0


def test_mixed_stream_resyncs_after_a_fake_header() -> None:
    ack = ubx.ack_bytes(False, 0x06, 0x00)
    fake = b"\xb5\x62\x06\x08\x20\x00" + b"\x01" * 10  # claims 32 bytes, checksum never fits
    framer = ubx.MixedStreamFramer()
    items = framer.feed(fake + ack + (GGA + "\r\n").encode() + b"\x00" * 40)
    assert ubx.UbxFrame(0x05, 0x00, b"\x06\x00") in items
    assert GGA in items
    assert framer.ubx_bad_checksum == 1


def test_mixed_stream_ignores_impossible_lengths_without_waiting() -> None:
    framer = ubx.MixedStreamFramer(max_payload_bytes=64)
    items = framer.feed(b"\xb5\x62\x01\x02\xff\xff" + (GGA + "\r\n").encode())
    assert items == [GGA]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=800))
def test_random_bytes_never_raise_and_frames_always_verify(data: bytes) -> None:
    framer = ubx.MixedStreamFramer()
    decoder = NmeaDecoder()
    for item in framer.feed(data):
        if isinstance(item, ubx.UbxFrame):
            raw = item.to_bytes()
            assert raw[-2:] == fletcher(raw[2:-2])
        else:
            decoder.decode_line(item)
    assert len(framer._held) <= framer.max_payload_bytes + 8


@settings(max_examples=200, deadline=None)
@given(
    st.binary(max_size=100).filter(lambda b: b"\xb5" not in b),
    st.binary(max_size=100),
    st.integers(0, 255),
    st.integers(0, 255),
    st.binary(max_size=40),
)
def test_a_frame_inside_noise_is_found(
    before: bytes, after: bytes, cls: int, msg_id: int, payload: bytes
) -> None:
    framer = ubx.MixedStreamFramer()
    frame = ubx.frame_bytes(cls, msg_id, payload)
    items = framer.feed(before + frame + after)
    assert ubx.UbxFrame(cls, msg_id, payload) in items


def test_nav_epoch_from_sol_alone_and_malformed_frames_counted() -> None:
    from pyubx2 import GET, UBXMessage, llh2ecef

    from gyrogate.drivers.gps.ubx_nav import NavEpochAssembler

    x, y, z = llh2ecef(42.6977, 23.3219, 590.0)

    def sol(itow_ms: int) -> ubx.UbxFrame:
        msg = UBXMessage(
            "NAV",
            "NAV-SOL",
            GET,
            iTOW=itow_ms,
            week=2288,
            gpsFix=3,
            gpsfixOK=1,
            wknSet=1,
            towSet=1,
            ecefX=round(x * 100),
            ecefY=round(y * 100),
            ecefZ=round(z * 100),
            ecefVX=100,
            numSV=7,
        )
        return ubx.parse_frame(msg.serialize())

    nav = NavEpochAssembler()
    nav.geoid_sep_m = 40.0
    assert nav.push(sol(252_818_000)) == []
    assert nav.push(ubx.UbxFrame(0x01, 0x06, b"\x00" * 10)) == []  # runt NAV-SOL
    assert nav.malformed == 1
    (fix,) = nav.push(sol(252_819_000))  # the next epoch ends the first
    assert fix.t_unix_s == 1_700_000_000.0  # week 2288 + 252818 s, 18 leap seconds
    assert (fix.lat_deg, fix.lon_deg) == pytest.approx((42.6977, 23.3219), abs=1e-7)
    assert fix.alt_m == pytest.approx(550.0, abs=0.02)
    # 1 m/s along ECEF x, seen from there: its horizontal part
    lat, lon = math.radians(42.6977), math.radians(23.3219)
    horizontal = math.hypot(math.sin(lat) * math.cos(lon), math.sin(lon))
    assert fix.valid and fix.num_sats == 7 and fix.speed_mps == pytest.approx(horizontal, abs=0.01)
    assert nav.flush() is not None and nav.flush() is None


@settings(deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from([0x02, 0x04, 0x06, 0x12, 0x20, 0x21, 0x30]), st.binary(max_size=60)
        ),
        max_size=20,
    )
)
def test_nav_assembler_never_raises_on_any_nav_frames(frames) -> None:
    from gyrogate.drivers.gps.ubx_nav import NavEpochAssembler

    nav = NavEpochAssembler()
    for msg_id, payload in frames:
        nav.push(ubx.UbxFrame(0x01, msg_id, payload))
    nav.flush()
