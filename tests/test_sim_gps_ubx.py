"""The u-blox 6 UBX model of the GPS emulator: configuration answers and NAV messages, checked
against pyubx2's message definitions (no I/O)."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyubx2 import POLL, SET, UBXMessage, UBXReader, ecef2llh

from gyrogate.drivers.gps import ubx
from gyrogate.records import GpsFix
from gyrogate.sim.gps_sentences import SENTENCE_ORDER, sky
from gyrogate.sim.gps_ubx import NavInput, Ublox6Config, nav_frames

T0 = 1_700_000_000.0  # 2023-11-14T22:13:20Z
FIX = GpsFix(T0, 42.6977, 23.3219, 550.0, 13.4, 63.5, True, 0.9, 9)


def config() -> Ublox6Config:
    return Ublox6Config(SENTENCE_ORDER, SENTENCE_ORDER, ("GST", "ZDA"))


def answer(cfg: Ublox6Config, frame: bytes) -> list:
    reply = cfg.handle(ubx.parse_frame(frame))
    return [UBXReader.parse(f) for f in reply.frames]


def test_mon_ver_names_the_firmware_7_03():
    (ver,) = answer(config(), UBXMessage("MON", "MON-VER", POLL).serialize())
    assert ver.identity == "MON-VER"
    assert ver.swVersion.rstrip(b"\0") == b"7.03 (45969)"
    assert ver.hwVersion.rstrip(b"\0") == b"00040007"
    assert ver.extension_01.rstrip(b"\0") == b"7.03 (45969)"  # the romVersion


def test_cfg_msg_poll_and_both_set_forms():
    cfg = config()
    poll = ubx.frame_bytes(0x06, 0x01, bytes((0xF0, 0x04)))
    msg, ack = answer(cfg, poll)
    assert (msg.identity, msg.msgClass, msg.msgID, msg.rateUART1) == ("CFG-MSG", 0xF0, 4, 1)
    assert (ack.identity, ack.clsID, ack.msgID) == ("ACK-ACK", 0x06, 0x01)
    assert answer(cfg, ubx.cfg_msg("RMC", 0))[0].identity == "ACK-ACK"
    long_form = UBXMessage("CFG", "CFG-MSG", SET, msgClass=0x01, msgID=0x06, rateUART1=2)
    assert answer(cfg, long_form.serialize())[0].identity == "ACK-ACK"
    assert cfg.nmea_rates()["RMC"] == 0 and cfg.nav_rates()["SOL"] == 2
    assert answer(cfg, poll)[0].rateUART1 == 0


@pytest.mark.parametrize(
    "payload",
    [
        bytes((0x01, 0x07, 1)),  # NAV-PVT: u-blox 7 and later
        bytes((0x01, 0x35, 1)),  # NAV-SAT: u-blox 8 and later
        bytes((0xF0, 0x08, 1)),  # ZDA: not written by the emulator
        bytes((0x01,)),  # no such form
    ],
)
def test_cfg_msg_for_what_is_not_there_is_naked(payload):
    (nak,) = answer(config(), ubx.frame_bytes(0x06, 0x01, payload))
    assert (nak.identity, nak.clsID, nak.msgID) == ("ACK-NAK", 0x06, 0x01)


def test_off_only_sentences_may_be_kept_off():
    assert answer(config(), ubx.frame_bytes(0x06, 0x01, bytes((0xF0, 0x08, 0))))[0].identity == (
        "ACK-ACK"
    )


def test_cfg_prt_poll_then_set_protocols_and_baud():
    cfg = config()
    prt, ack = answer(cfg, ubx.frame_bytes(0x06, 0x00))
    assert prt.identity == "CFG-PRT" and ack.identity == "ACK-ACK"
    assert (prt.portID, prt.baudRate, prt.charLen, prt.parity, prt.nStopBits) == (1, 9600, 3, 4, 0)
    assert (prt.inUBX, prt.inNMEA, prt.outUBX, prt.outNMEA) == (1, 1, 1, 1)
    set_ubx_only = UBXMessage(
        "CFG",
        "CFG-PRT",
        SET,
        portID=1,
        charLen=3,
        parity=4,
        baudRate=38400,
        inUBX=1,
        inNMEA=1,
        outUBX=1,
    )
    reply = cfg.handle(ubx.parse_frame(set_ubx_only.serialize()))
    assert reply.acked and reply.new_baud == 38400
    assert not cfg.nmea_out and cfg.ubx_out
    assert answer(cfg, ubx.frame_bytes(0x06, 0x00))[0].baudRate == 38400
    assert cfg.handle(ubx.parse_frame(ubx.cfg_prt_uart(9600, port_id=2))).acked is False


def test_cfg_rate_nav5_sbas_poll_and_set():
    cfg = config()
    rate, _ = answer(cfg, ubx.frame_bytes(0x06, 0x08))
    assert (rate.measRate, rate.navRate, rate.timeRef) == (1000, 1, 1)
    reply = cfg.handle(ubx.parse_frame(ubx.cfg_rate(5.0)))
    assert reply.acked and reply.period_changed and cfg.meas_rate_ms == 200
    assert cfg.handle(ubx.parse_frame(ubx.cfg_rate_ms(100))).acked is False

    nav5, _ = answer(cfg, ubx.frame_bytes(0x06, 0x24))
    assert (nav5.dynModel, nav5.fixMode, nav5.minElev) == (0, 3, 5)
    automotive = UBXMessage("CFG", "CFG-NAV5", SET, dyn=1, dynModel=4, fixMode=2, minElev=30)
    assert answer(cfg, automotive.serialize())[0].identity == "ACK-ACK"
    nav5, _ = answer(cfg, ubx.frame_bytes(0x06, 0x24))
    assert (nav5.dynModel, nav5.fixMode, nav5.minElev) == (4, 3, 5)  # only the masked field
    bad = UBXMessage("CFG", "CFG-NAV5", SET, dyn=1, dynModel=1)
    assert answer(cfg, bad.serialize())[0].identity == "ACK-NAK"

    sbas, _ = answer(cfg, ubx.frame_bytes(0x06, 0x16))
    assert sbas.enabled == 1 and sbas.maxSBAS == 3
    off = UBXMessage("CFG", "CFG-SBAS", SET, enabled=0, maxSBAS=0)
    assert answer(cfg, off.serialize())[0].identity == "ACK-ACK"
    assert answer(cfg, ubx.frame_bytes(0x06, 0x16))[0].enabled == 0


def test_unknown_cfg_is_naked_and_other_classes_are_not_answered():
    cfg = config()
    assert answer(cfg, ubx.frame_bytes(0x06, 0x7F, b"\x00"))[0].identity == "ACK-NAK"
    assert answer(cfg, ubx.frame_bytes(0x01, 0x07)) == []  # a NAV-PVT poll: no such message
    assert cfg.ignored == 1


def parse_all(frames: list[bytes]) -> dict:
    return {m.identity: m for m in (UBXReader.parse(f) for f in frames)}


def test_nav_messages_carry_the_fix():
    names = ["SVINFO", "SOL", "POSLLH", "VELNED", "TIMEUTC", "TIMEGPS", "DOP", "STATUS"]
    frames = nav_frames(NavInput(FIX, sky(9, 0.0), climb_mps=0.5), names)
    ids = [f[3] for f in frames]
    assert ids == sorted(ids)  # the receiver writes them in id order
    m = parse_all(frames)
    # GPS time of 2023-11-14T22:13:20Z: week 2288, 252818 s into it (18 leap seconds).
    assert (m["NAV-SOL"].week, m["NAV-SOL"].iTOW) == (2288, 252_818_000)
    assert m["NAV-TIMEGPS"].leapS == 18 and m["NAV-TIMEGPS"].towValid == 1
    utc = m["NAV-TIMEUTC"]
    assert (utc.year, utc.month, utc.day, utc.hour, utc.min, utc.sec) == (2023, 11, 14, 22, 13, 20)
    llh = m["NAV-POSLLH"]
    assert llh.lat == pytest.approx(42.6977, abs=1e-7) and llh.lon == pytest.approx(
        23.3219, abs=1e-7
    )
    assert llh.hMSL == 550_000 and llh.height == 590_000  # geoid 40 m above the ellipsoid
    sol = m["NAV-SOL"]
    assert (sol.gpsFix, sol.gpsfixOK, sol.numSV) == (3, 1, 9)
    lat, lon, height = ecef2llh(sol.ecefX / 100, sol.ecefY / 100, sol.ecefZ / 100)
    assert (lat, lon) == pytest.approx((42.6977, 23.3219), abs=1e-6)
    assert height == pytest.approx(590.0, abs=0.02)  # ECEF comes in cm
    vel = m["NAV-VELNED"]
    assert vel.gSpeed == 1340 and vel.heading == pytest.approx(63.5) and vel.velD == -50
    assert math.hypot(vel.velN, vel.velE) == pytest.approx(1340, abs=1)
    assert m["NAV-DOP"].hDOP == pytest.approx(0.9) and m["NAV-DOP"].pDOP == pytest.approx(1.44)
    sv = m["NAV-SVINFO"]
    used = [getattr(sv, f"svUsed_{i:02d}") for i in range(1, sv.numCh + 1)]
    assert sv.numCh == 12 and sum(used) == 9


def test_nav_messages_without_a_fix():
    lost = GpsFix(T0, math.nan, math.nan, math.nan, math.nan, math.nan, False, 99.99, 0)
    m = parse_all(nav_frames(NavInput(lost, sky(0, 0.0)), ["SOL", "DOP", "SVINFO", "TIMEUTC"]))
    assert (m["NAV-SOL"].gpsFix, m["NAV-SOL"].gpsfixOK) == (0, 0)
    assert m["NAV-DOP"].pDOP == pytest.approx(99.99)
    assert m["NAV-TIMEUTC"].validUTC == 1  # the receiver still knows the time
    cold = parse_all(nav_frames(NavInput(lost, [], has_time=False), ["TIMEUTC", "SOL"]))
    assert cold["NAV-TIMEUTC"].validUTC == 0 and cold["NAV-SOL"].towSet == 0


def test_cfg_prt_payload_layout_matches_pyubx2():
    cfg = config()
    payload = cfg.handle(ubx.parse_frame(ubx.frame_bytes(0x06, 0x00))).frames[0][6:-2]
    assert len(payload) == 20
    assert struct.unpack_from("<I", payload, 8)[0] == 9600


@settings(deadline=None, max_examples=300)
@given(
    st.integers(0, 255),
    st.integers(0, 255),
    st.one_of(st.binary(max_size=48), st.sampled_from([b"", b"\xf0\x04", b"\x01\x06\x01"])),
)
def test_any_command_gets_a_well_formed_answer_or_none(msg_class, msg_id, payload):
    cfg = config()
    reply = cfg.handle(ubx.UbxFrame(msg_class, msg_id, payload))
    for frame in reply.frames:
        ubx.parse_frame(frame)  # checksums and lengths right
    acks = [f for f in reply.frames if f[2] == ubx.CLASS_ACK]
    assert len(acks) == (1 if msg_class == ubx.CLASS_CFG else 0)
    assert cfg.meas_rate_ms >= 200 and cfg.baud in ubx.STANDARD_BAUDS
