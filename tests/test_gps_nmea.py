"""NMEA codec of the GPS driver: framing, checksums, decoding, epoch merging (no I/O)."""

from __future__ import annotations

import calendar
import datetime as dt
import functools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gyrogate.drivers.gps.epoch import EpochAssembler
from gyrogate.drivers.gps.nmea import (
    KNOT_MPS,
    BadChecksum,
    Gga,
    Gsa,
    Gsv,
    NmeaDecoder,
    NmeaFramer,
    Nonsense,
    Rmc,
    Truncated,
    Txt,
    UnknownSentence,
    Vtg,
    checksum,
    decode_sentence,
    has_valid_checksum,
)
from gyrogate.records import GpsFix
from gyrogate.sim.gps_sentences import BANNER, epoch_bodies, sentence_bytes, sky

NO_FIX_RMC = "$GPRMC,,V,,,,,,,,,,N*53"
NO_FIX_GGA = "$GPGGA,,,,,,0,00,99.99,,,,,,*48"
# u-blox 6 output (receiver description examples; checksums computed independently below).
RMC = "$GPRMC,083559.00,A,4717.11437,N,00833.91522,E,0.004,77.52,091202,,,A*57"
GGA = "$GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,*5B"
VTG = "$GPVTG,77.52,T,,M,0.004,N,0.008,K,A*06"
GSA = "$GPGSA,A,3,23,29,07,08,09,18,26,28,,,,,1.94,1.18,1.54*0D"
GSV = "$GPGSV,3,1,10,23,38,230,44,29,71,156,47,07,29,116,41,08,09,081,36*7F"
GLL = "$GPGLL,4717.11364,N,00833.91565,E,092321.00,A,A*60"
TXT = "$GPTXT,01,01,02,u-blox ag - www.u-blox.com*50"
KNOWN = [NO_FIX_RMC, NO_FIX_GGA, RMC, GGA, VTG, GSA, GSV, GLL, TXT]


def xor_checksum(line: str) -> int:
    """Independent reference: XOR of the characters between '$' and '*'."""
    return functools.reduce(lambda a, c: a ^ ord(c), line[1 : line.index("*")], 0)


@pytest.mark.parametrize("line", KNOWN)
def test_known_sentences_checksums_verify(line: str) -> None:
    assert xor_checksum(line) == int(line[-2:], 16)
    assert checksum(line[1:-3]) == int(line[-2:], 16)
    assert has_valid_checksum(line)
    assert not has_valid_checksum(line[:-2] + f"{int(line[-2:], 16) ^ 0x10:02X}")


def test_reference_no_fix_forms_decode_as_no_fix() -> None:
    rmc = decode_sentence(NO_FIX_RMC)
    gga = decode_sentence(NO_FIX_GGA)
    assert isinstance(rmc, Rmc) and isinstance(gga, Gga)
    assert not rmc.valid and rmc.time_tag == "" and rmc.date is None
    assert math.isnan(rmc.lat_deg) and math.isnan(rmc.speed_mps)
    assert gga.quality == 0 and gga.num_sats == 0 and gga.hdop == pytest.approx(99.99)


def test_ublox_sentences_decode_to_values() -> None:
    rmc = decode_sentence(RMC)
    assert isinstance(rmc, Rmc) and rmc.valid
    assert rmc.time_of_day_s == pytest.approx(8 * 3600 + 35 * 60 + 59)
    assert rmc.date == dt.date(2002, 12, 9)
    assert rmc.lat_deg == pytest.approx(47 + 17.11437 / 60, abs=1e-9)
    assert rmc.lon_deg == pytest.approx(8 + 33.91522 / 60, abs=1e-9)
    assert rmc.speed_mps == pytest.approx(0.004 * 1852 / 3600)
    assert rmc.course_deg == pytest.approx(77.52)
    gga = decode_sentence(GGA)
    assert isinstance(gga, Gga)
    assert (gga.quality, gga.num_sats) == (1, 8)
    assert gga.hdop == pytest.approx(1.01) and gga.alt_m == pytest.approx(499.6)
    vtg = decode_sentence(VTG)
    assert isinstance(vtg, Vtg) and vtg.course_deg == pytest.approx(77.52)
    gsa = decode_sentence(GSA)
    assert isinstance(gsa, Gsa) and gsa.prns == (23, 29, 7, 8, 9, 18, 26, 28)
    assert (gsa.pdop, gsa.hdop, gsa.vdop) == pytest.approx((1.94, 1.18, 1.54))
    gsv = decode_sentence(GSV)
    assert isinstance(gsv, Gsv) and (gsv.num_messages, gsv.msg_num, gsv.num_in_view) == (3, 1, 10)
    assert [s.prn for s in gsv.satellites] == [23, 29, 7, 8]
    assert gsv.satellites[3].azimuth_deg == 81
    txt = decode_sentence(TXT)
    assert isinstance(txt, Txt) and txt.text == "u-blox ag - www.u-blox.com"


def test_southern_western_hemispheres_are_negative() -> None:
    body = "GPGLL,3351.12345,S,07036.54321,W,120000.00,A,A"
    delta = decode_sentence(f"${body}*{checksum(body):02X}")
    assert delta.lat_deg == pytest.approx(-(33 + 51.12345 / 60), abs=1e-9)
    assert delta.lon_deg == pytest.approx(-(70 + 36.54321 / 60), abs=1e-9)


@pytest.mark.parametrize(
    ("line", "error"),
    [
        (RMC[:-2] + "58", BadChecksum),
        (RMC[:40], Truncated),
        (RMC[:-1], Truncated),
        ("$GPZDA,082710.00,16,09,2002,00,00*64", UnknownSentence),
        ("$" + "GPRMC,083559.00,A,4797.11437,N,00833.91522,E,,,091202,,,A", Nonsense),
        ("$GPRMC*XY", Nonsense),
    ],
)
def test_bad_lines_raise_the_right_error(line: str, error: type[Exception]) -> None:
    if line.count("*") == 0 and error is Nonsense:
        body = line[1:]
        line = f"${body}*{checksum(body):02X}"
    with pytest.raises(error):
        decode_sentence(line)


def test_decoder_counts_and_drops_bad_lines() -> None:
    decoder = NmeaDecoder()
    stream = (
        b"\x00\x00noise"
        + (RMC[:-2] + "58\r\n").encode()
        + RMC[:30].encode()
        + (GGA + "\r\n").encode()
        + b"$GPZDA,082710.00,16,09,2002,00,00*64\r\n"
        + b"$" + b"A" * 300 + b"\r\n"
        + (VTG + "\r\n").encode()
    )  # fmt: skip
    deltas = decoder.feed(stream)
    assert [d.kind for d in deltas] == ["GGA", "VTG"]
    s = decoder.stats
    assert (s.bad_checksum, s.truncated, s.unknown, s.overlong) == (1, 1, 1, 1)
    assert s.garbage_bytes >= 7 + 300 - 128
    assert s.sentences == 2


def test_framer_buffer_stays_bounded() -> None:
    framer = NmeaFramer(max_line_bytes=100)
    framer.feed(b"$GPGGA,")
    for _ in range(50):
        assert framer.feed(b"7" * 97) == []
        assert len(framer._partial) <= 100
    assert framer.stats.overlong == 1
    assert framer.stats.garbage_bytes > 40 * 97
    assert framer.feed(("\r\n" + GGA + "\r\n").encode()) == [GGA]


def test_framer_splits_on_any_line_end_and_nul() -> None:
    framer = NmeaFramer()
    lines = framer.feed(f"{RMC}\r{GGA}\n{VTG}\x00{GLL}\r\n".encode())
    assert lines == [RMC, GGA, GLL]
    assert framer.stats.truncated == 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_never_raise_nor_yield_bad_checksums(data: bytes) -> None:
    framer = NmeaFramer()
    decoder = NmeaDecoder()
    for line in framer.feed(data):
        assert line.startswith("$") and "\r" not in line and "\n" not in line
        if decoder.decode_line(line) is not None:
            assert xor_checksum(line) == int(line[-2:], 16)
    decoder.feed(data)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.binary(max_size=40), max_size=30), st.data())
def test_chunking_does_not_change_the_lines(junk: list[bytes], data: st.DataObject) -> None:
    parts = []
    for k, j in enumerate(junk):
        parts += [j, (KNOWN[k % len(KNOWN)] + "\r\n").encode()]
    stream = b"".join(parts)
    whole = NmeaFramer().feed(stream)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=20)))
    framer = NmeaFramer()
    pieces = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)]
    chunked = [line for piece in pieces for line in framer.feed(piece)]
    assert chunked == whole


_printable_not_dollar = st.integers(0x20, 0x7E).filter(lambda b: b != 0x24)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(KNOWN), st.data())
def test_single_byte_corruption_is_always_rejected(line: str, data: st.DataObject) -> None:
    star = line.index("*")
    pos = data.draw(st.integers(1, star - 1))
    new = data.draw(_printable_not_dollar.filter(lambda b: b != ord(line[pos])))
    corrupted = line[:pos] + chr(new) + line[pos + 1 :]
    decoder = NmeaDecoder()
    assert decoder.feed((corrupted + "\r\n").encode()) == []
    s = decoder.stats
    assert s.bad_checksum + s.truncated + s.nonsense == 1


@settings(max_examples=200, deadline=None)
@given(
    st.binary(max_size=80),
    st.sampled_from(KNOWN),
    st.integers(0, 80),
    st.binary(min_size=1, max_size=5),
)
def test_random_corruption_of_valid_stream_never_raises(
    junk: bytes, line: str, pos: int, insert: bytes
) -> None:
    raw = (line + "\r\n").encode()
    pos = min(pos, len(raw))
    stream = junk + raw[:pos] + insert + raw[pos:] + (GGA + "\r\n").encode()
    framer = NmeaFramer()
    decoder = NmeaDecoder()
    kinds = []
    for candidate in framer.feed(stream):
        delta = decoder.decode_line(candidate)
        if delta is not None:
            assert has_valid_checksum(candidate)
            kinds.append(delta.kind)
    assert kinds[-1:] == ["GGA"]  # the line after the damage survives


# --- the emulator's encoder against the driver's decoder ---


@settings(max_examples=200, deadline=None)
@given(
    lat=st.floats(-89.9, 89.9),
    lon=st.floats(-179.9, 179.9),
    speed=st.floats(0.0, 70.0),
    course=st.floats(0.0, 359.99),
    t=st.floats(946_684_800.0, 3_471_292_799.0),  # two-digit years: 1980-2079
)
def test_encoded_epoch_decodes_to_the_fix(
    lat: float, lon: float, speed: float, course: float, t: float
) -> None:
    fix = GpsFix(t, lat, lon, 321.4, speed, course, True, 1.3, 7)
    lines = b"".join(sentence_bytes(b) for b in epoch_bodies(fix, sky(7, 0.0)))
    decoder = NmeaDecoder()
    assembler = EpochAssembler()
    fixes = [f for d in decoder.feed(lines) for f in assembler.push(d)]
    assert decoder.stats.bad_checksum == 0 and decoder.stats.nonsense == 0
    assert len(fixes) == 1
    got = fixes[0]
    half_lsb_deg = 0.5e-5 / 60.0  # NMEA gives 1e-5 minutes
    assert got.lat_deg == pytest.approx(lat, abs=half_lsb_deg + 1e-12)
    assert got.lon_deg == pytest.approx(lon, abs=half_lsb_deg + 1e-12)
    assert got.speed_mps == pytest.approx(speed, abs=0.0005 * KNOT_MPS + 1e-9)
    assert (got.course_deg - course + 180) % 360 - 180 == pytest.approx(0, abs=0.005 + 1e-9)
    assert got.t_unix_s == pytest.approx(t, abs=0.005 + 1e-6)
    assert got.valid and got.num_sats == 7 and got.hdop == pytest.approx(1.3)


def test_banner_lines_are_valid_txt() -> None:
    decoder = NmeaDecoder()
    deltas = decoder.feed(b"".join(sentence_bytes(b) for b in BANNER))
    assert [d.kind for d in deltas] == ["TXT"] * len(BANNER)
    assert deltas[2].text.startswith("ROM CORE 7.03")


# --- epoch merging ---


def _epoch(tag: str, date: str = "141123", valid: bool = True) -> list[str]:
    if not valid:
        bodies = [f"GPRMC,{tag},V,,,,,,,{date},,,N", "GPVTG,,,,,,,,,N"]
        bodies += [f"GPGGA,{tag},,,,,0,00,99.99,,,,,,", "GPGSA,A,1,,,,,,,,,,,,,99.99,99.99,99.99"]
        bodies += ["GPGSV,1,1,00", f"GPGLL,,,,,{tag},V,N"]
    else:
        pos = "4241.86200,N,02319.31400,E"
        bodies = [
            f"GPRMC,{tag},A,{pos},10.000,90.00,{date},,,A",
            "GPVTG,90.00,T,,M,10.000,N,18.520,K,A",
            f"GPGGA,{tag},{pos},1,09,0.90,550.0,M,40.0,M,,",
            "GPGSA,A,3,12,25,14,31,02,29,06,24,21,,,,1.44,0.90,1.12",
            "GPGSV,1,1,01,12,71,156,47",
            f"GPGLL,{pos},{tag},A,A",
        ]
    return [f"${b}*{checksum(b):02X}" for b in bodies]


def _push_all(assembler: EpochAssembler, lines: list[str]) -> list[GpsFix]:
    return [f for line in lines for f in assembler.push(decode_sentence(line))]


def test_one_fix_per_epoch_emitted_at_gga() -> None:
    assembler = EpochAssembler()
    lines = _epoch("221320.00")
    out_per_line = [assembler.push(decode_sentence(line)) for line in lines]
    assert [len(o) for o in out_per_line] == [0, 0, 1, 0, 0, 0]
    fix = out_per_line[2][0]
    assert fix.t_unix_s == calendar.timegm((2023, 11, 14, 22, 13, 20))
    assert fix.speed_mps == pytest.approx(10 * 1852 / 3600)
    assert fix.course_deg == pytest.approx(90.0)
    assert fix.valid and fix.hdop == pytest.approx(0.9) and fix.num_sats == 9
    assert fix.alt_m == pytest.approx(550.0)
    assert _push_all(assembler, _epoch("221320.20")) != []


def test_epoch_without_gga_is_emitted_when_the_next_starts() -> None:
    assembler = EpochAssembler()
    first = [line for line in _epoch("221320.00") if "GGA" not in line]
    assert _push_all(assembler, first) == []
    fixes = _push_all(assembler, _epoch("221321.00"))
    assert [f.t_unix_s % 60 for f in fixes] == pytest.approx([20.0, 21.0])
    assert math.isnan(fixes[0].alt_m) and fixes[0].valid


def test_validity_needs_rmc_a_and_gga_quality() -> None:
    assembler = EpochAssembler()
    lines = _epoch("221320.00")
    body = lines[2][1:-3].replace(",1,09,", ",0,09,")
    lines[2] = f"${body}*{checksum(body):02X}"
    (fix,) = _push_all(assembler, lines)
    assert not fix.valid


def test_no_fix_forms_without_time_separate_epochs() -> None:
    assembler = EpochAssembler()
    cold = [NO_FIX_RMC, "$GPVTG,,,,,,,,,N*30", NO_FIX_GGA, "$GPGLL,,,,,,V,N*64"]
    fixes = _push_all(assembler, cold + cold + cold)
    assert len(fixes) == 3
    assert all(not f.valid and math.isnan(f.t_unix_s) and math.isnan(f.lat_deg) for f in fixes)


def test_date_rolls_over_midnight_without_rmc() -> None:
    assembler = EpochAssembler()
    _push_all(assembler, _epoch("235959.00", date="311223"))
    gga_only = [line for line in _epoch("000000.00") if "GGA" in line]
    assembler.required = frozenset({"GGA"})
    (fix,) = _push_all(assembler, gga_only)
    assert fix.t_unix_s == calendar.timegm((2024, 1, 1, 0, 0, 0))


def test_flush_emits_once_and_keeps_absorbing() -> None:
    assembler = EpochAssembler()
    lines = _epoch("221320.00")
    _push_all(assembler, lines[:2])
    fix = assembler.flush()
    assert fix is not None and fix.t_unix_s % 60 == pytest.approx(20.0)
    assert assembler.flush() is None
    assert _push_all(assembler, lines[2:]) == []


def test_sky_tracker_keeps_a_whole_gsv_group_only():
    from gyrogate.drivers.gps.nmea import decode_sentence, format_sentence
    from gyrogate.drivers.gps.sky import SkyTracker

    def push(tracker, body):
        tracker.push(decode_sentence(format_sentence(body)))

    tracker = SkyTracker()
    push(tracker, "GPGSA,A,3,12,25,,,,,,,,,,,1.44,0.90,1.12")
    push(tracker, "GPGSV,2,1,05,12,71,156,47,25,63,287,45,14,52,052,43,31,45,210,41")
    assert tracker.sky.satellites == ()  # half a group: nothing yet
    push(tracker, "GPGSV,2,2,05,18,12,015,")
    assert [s.prn for s in tracker.sky.satellites] == [12, 25, 14, 31, 18]
    assert tracker.sky.used == 2 and math.isnan(tracker.sky.satellites[-1].snr_dbhz)
    push(tracker, "GPGSV,2,2,05,18,12,015,")  # a second half without its first: ignored
    assert len(tracker.sky.satellites) == 5
    push(tracker, "GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,")
    assert tracker.sky.geoid_sep_m == 48.0 and tracker.sky.pdop == 1.44
