"""The GPS driver against the LEA-6S emulator over a real pseudo-terminal opened by pyserial."""

from __future__ import annotations

import asyncio
import functools
import itertools
import math
import time
from collections.abc import Iterator

import pytest
import serial
from pyubx2 import NMEA_PROTOCOL, SET, UBX_PROTOCOL, UBXMessage, UBXReader

from gyrogate.drivers.gps import GpsConfigError, GpsReceiver, GpsTimeoutError, ubx
from gyrogate.drivers.gps.nmea import KNOT_MPS
from gyrogate.records import GpsFix
from gyrogate.sim.clock import ManualClock, ScaledClock
from gyrogate.sim.gps import GpsEmulator, GpsFault

T0_UNIX_S = 1_700_000_000.0
SPEED = 20.0  # simulated seconds per wall second in these tests
HALF_LSB_DEG = 0.5e-5 / 60.0  # NMEA positions have 1e-5 minute resolution


class CruisingGps:
    """A car driving straight out of Sofia at constant speed and course."""

    def __init__(self, speed_mps: float = 13.4, course_deg: float = 63.5) -> None:
        self.speed_mps = speed_mps
        self.course_deg = course_deg

    def fix(self, t_s: float) -> GpsFix:
        d = self.speed_mps * t_s
        north = d * math.cos(math.radians(self.course_deg))
        east = d * math.sin(math.radians(self.course_deg))
        lat = 42.6977 + north / 111_132.0
        lon = 23.3219 + east / (111_320.0 * math.cos(math.radians(lat)))
        return GpsFix(T0_UNIX_S + t_s, lat, lon, 550.0 + 0.1 * t_s, 13.4, 63.5, True, 1.1, 8)


@pytest.fixture
def emulator() -> Iterator[GpsEmulator]:
    with GpsEmulator(CruisingGps(), ScaledClock(SPEED)) as emu:
        yield emu


@pytest.fixture
def receiver(emulator: GpsEmulator) -> Iterator[GpsReceiver]:
    with serial.Serial(emulator.port, baudrate=9600, timeout=0.05) as port:
        yield GpsReceiver(port, fix_timeout_s=2.0, ack_timeout_s=1.0)


def xor_ok(line: bytes) -> bool:
    body, _, cs = line.rstrip(b"\r\n").partition(b"*")
    return functools.reduce(lambda a, c: a ^ c, body[1:], 0) == int(cs, 16)


def read_lines(port: serial.Serial, n: int, timeout_s: float = 3.0) -> list[bytes]:
    lines: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while len(lines) < n and time.monotonic() < deadline:
        line = port.readline()
        if line:
            lines.append(line)
    return lines


def test_fixes_match_the_source(emulator: GpsEmulator, receiver: GpsReceiver) -> None:
    source = CruisingGps()
    fixes = list(receiver.read_fixes(count=4))
    for fix in fixes:
        t_s = round(fix.t_unix_s - T0_UNIX_S, 2)
        assert t_s == pytest.approx(round(t_s))  # 1 Hz epochs on whole seconds
        truth = source.fix(t_s)
        assert fix.valid
        assert fix.lat_deg == pytest.approx(truth.lat_deg, abs=HALF_LSB_DEG + 1e-12)
        assert fix.lon_deg == pytest.approx(truth.lon_deg, abs=HALF_LSB_DEG + 1e-12)
        assert fix.alt_m == pytest.approx(truth.alt_m, abs=0.05 + 1e-9)
        assert fix.speed_mps == pytest.approx(13.4, abs=0.0005 * KNOT_MPS)  # knots, 3 decimals
        assert fix.course_deg == pytest.approx(63.5, abs=0.005)
        assert fix.hdop == pytest.approx(1.1) and fix.num_sats == 8
    assert [f.t_unix_s - fixes[0].t_unix_s for f in fixes] == pytest.approx([0, 1, 2, 3])
    s = receiver.stats
    assert s.bad_checksums == s.truncated == s.nonsense == s.garbage_bytes == 0
    assert s.fixes >= 4 and s.last_fix_t_unix_s == fixes[-1].t_unix_s


def test_banner_then_epochs_with_valid_checksums() -> None:
    emu = GpsEmulator(CruisingGps(), ScaledClock(SPEED))
    with serial.Serial(emu.port, baudrate=9600, timeout=0.2) as port, emu:
        lines = read_lines(port, 5 + 16)
    assert all(line.startswith(b"$GPTXT,01,01,02,") for line in lines[:5])
    assert b"u-blox ag - www.u-blox.com*50" in lines[0]
    kinds = [line[3:6] for line in lines[5:13]]
    assert kinds == [b"RMC", b"VTG", b"GGA", b"GSA", b"GSV", b"GSV", b"GSV", b"GLL"]
    assert all(xor_ok(line) and line.endswith(b"\r\n") for line in lines)


def test_epoch_takes_line_time_at_9600_baud() -> None:
    clock = ManualClock()
    emu = GpsEmulator(clock=clock, banner=False)
    byte_s = 10 / 9600  # 8N1: 10 bits per byte
    with serial.Serial(emu.port, baudrate=9600, timeout=0.05) as port, emu:
        clock.set(0.1)  # the first epoch started at t = 0
        time.sleep(0.2)
        early = port.read(4096)
        clock.set(1.0 - 1e-6)
        time.sleep(0.2)
        rest = port.read(4096)
    first, second = (early + rest).split(b"\r\n")[:2]
    # Only the RMC has fully left the UART after 0.1 s; the VTG is still on the wire.
    assert early == first + b"\r\n" and first.startswith(b"$GPRMC")
    assert len(early) * byte_s <= 0.1 < (len(early) + len(second) + 2) * byte_s
    epoch_s = (len(early) + len(rest)) * byte_s
    assert 0.4 < epoch_s < 1.0  # a full epoch fits in 1 s but takes a visible part of it


def test_rate_5hz_via_ubx_gives_five_fixes_per_second(
    emulator: GpsEmulator, receiver: GpsReceiver
) -> None:
    receiver.set_baud(115200)
    assert receiver.port.baudrate == 115200 and emulator.baud == 115200
    receiver.configure_rate(5.0)
    assert emulator.rate_hz == pytest.approx(5.0)
    receiver.poll(0.1)
    fixes = list(receiver.read_fixes(count=16))
    times = [f.t_unix_s for f in fixes]
    steps = [b - a for a, b in itertools.pairwise(times)]
    assert steps == pytest.approx([0.2] * len(steps), abs=0.006)
    assert all(f.valid for f in fixes)
    assert receiver.stats.acks == 2 and receiver.stats.naks == 0
    assert emulator.stats.sentences_dropped == 0


def test_rate_5hz_at_9600_with_two_sentences_fits(
    emulator: GpsEmulator, receiver: GpsReceiver
) -> None:
    for sentence in ("VTG", "GSA", "GSV", "GLL"):
        receiver.set_message_rate(sentence, 0)
    receiver.configure_rate(5.0)
    receiver.poll(0.1)
    fixes = list(receiver.read_fixes(count=12))
    steps = [b.t_unix_s - a.t_unix_s for a, b in itertools.pairwise(fixes)]
    assert steps == pytest.approx([0.2] * len(steps), abs=0.006)
    assert emulator.message_rates == {"RMC": 1, "VTG": 0, "GGA": 1, "GSA": 0, "GSV": 0, "GLL": 0}
    assert emulator.stats.sentences_dropped == 0


def test_rate_5hz_at_9600_with_all_sentences_falls_behind_then_drops(
    emulator: GpsEmulator, receiver: GpsReceiver
) -> None:
    receiver.configure_rate(5.0)
    fixes: list[GpsFix] = []
    deadline = time.monotonic() + 3.0
    while emulator.stats.sentences_dropped == 0 and time.monotonic() < deadline:
        fixes += receiver.poll(0.1)
    fixes += receiver.poll(0.3)
    assert emulator.stats.sentences_dropped > 0
    # The transmit buffer (4096 bytes at 960 bytes/s) holds seconds of backlog.
    lag_s = emulator.clock.now_s() - (fixes[-1].t_unix_s - T0_UNIX_S)
    assert lag_s > 2.0
    times = [f.t_unix_s for f in fixes]
    assert times == sorted(times) and len(set(times)) == len(times)
    assert receiver.stats.nonsense == 0


def test_nak_on_invalid_commands_raises(receiver: GpsReceiver) -> None:
    with pytest.raises(GpsConfigError, match="ACK-NAK"):
        receiver.command(ubx.cfg_rate_ms(100))  # 10 Hz: beyond the u-blox 6
    with pytest.raises(GpsConfigError, match=r"CFG-MSG.*ACK-NAK"):
        receiver.command(ubx.frame_bytes(0x06, 0x01, b"\x01\x07\x01"))  # NAV-PVT: not on u-blox 6
    with pytest.raises(GpsConfigError, match="ACK-NAK"):
        receiver.command(ubx.cfg_prt_uart(115200, port_id=2))
    with pytest.raises(ValueError):
        receiver.configure_rate(10.0)
    receiver.save_config()
    assert receiver.stats.naks == 3 and receiver.stats.acks == 1
    assert receiver.read_fix().valid  # still streaming


def test_silence_times_out_cleanly(emulator: GpsEmulator, receiver: GpsReceiver) -> None:
    receiver.ack_timeout_s = 0.3
    receiver.read_fix()
    emulator.silence(40.0)
    receiver.poll(0.1)
    started = time.monotonic()
    with pytest.raises(GpsTimeoutError):
        receiver.read_fix(timeout_s=0.4)
    assert time.monotonic() - started < 2.0
    with pytest.raises(GpsConfigError, match="did not acknowledge CFG-RATE"):
        receiver.command(ubx.cfg_rate(2.0), timeout_s=0.3)
    with pytest.raises(GpsConfigError):
        receiver.set_baud(38400)
    assert receiver.port.baudrate == 9600  # back to the speed that worked
    assert receiver.read_fix(timeout_s=3.0).valid  # talks again after the silence


def test_injected_faults_are_counted_and_never_crash() -> None:
    faults = [
        GpsFault(1.5, "garbage", n_bytes=64),
        GpsFault(2.5, "truncate", count=3),
        GpsFault(3.5, "bad_checksum", count=3),
        GpsFault(4.5, "garbage", n_bytes=64),
    ]
    with (
        GpsEmulator(CruisingGps(), ScaledClock(SPEED), faults=faults) as emu,
        GpsReceiver.open(emu.port, 9600) as rx,
    ):
        fixes = list(rx.read_fixes(count=7))
        assert emu.stats.truncated_written == 3 and emu.stats.bad_checksums_written == 3
    s = rx.stats
    assert s.garbage_bytes > 0
    assert s.truncated >= 3
    assert s.bad_checksums >= 3
    times = [f.t_unix_s for f in fixes]
    assert times == sorted(times) and len(set(times)) == len(times)
    assert all(f.valid for f in fixes)


def test_no_fix_period_gives_reference_forms_and_invalid_fixes() -> None:
    faults = [GpsFault(0.0, "no_fix", duration_s=2.5, keep_time=False)]
    with (
        GpsEmulator(CruisingGps(), ScaledClock(SPEED), faults=faults, banner=False) as emu,
        serial.Serial(emu.port, baudrate=9600, timeout=0.05) as port,
    ):
        lines = read_lines(port, 8)
        rx = GpsReceiver(port)
        fixes = list(rx.read_fixes(count=3))
    assert b"$GPRMC,,V,,,,,,,,,,N*53\r\n" in lines
    assert b"$GPGGA,,,,,,0,00,99.99,,,,,,*48\r\n" in lines
    assert not fixes[0].valid and math.isnan(fixes[0].lat_deg) and math.isnan(fixes[0].t_unix_s)
    assert fixes[-1].valid and fixes[-1].t_unix_s == pytest.approx(T0_UNIX_S + 3.0)


def test_wrong_reader_baud_sees_only_garbage(emulator: GpsEmulator) -> None:
    with serial.Serial(emulator.port, baudrate=4800, timeout=0.05) as port:
        rx = GpsReceiver(port)
        with pytest.raises(GpsTimeoutError):
            rx.read_fix(timeout_s=0.6)
        assert rx.stats.sentences == 0 and rx.stats.bytes_read > 0
        assert emulator.stats.bytes_scrambled > 0
        port.baudrate = 9600
        assert rx.read_fix(timeout_s=2.0).valid


def test_asyncio_reader(emulator: GpsEmulator, receiver: GpsReceiver) -> None:
    async def collect() -> tuple[list[GpsFix], bool]:
        got = []
        async for fix in receiver.fixes():
            got.append(fix)
            if len(got) == 3:
                break
        emulator.silence(30.0)
        timed_out = False
        try:
            async for _ in receiver.fixes(timeout_s=0.5):
                pass
        except GpsTimeoutError:
            timed_out = True
        return got, timed_out

    fixes, timed_out = asyncio.run(asyncio.wait_for(collect(), 10.0))
    assert [f.t_unix_s - fixes[0].t_unix_s for f in fixes] == pytest.approx([0, 1, 2])
    assert timed_out


def test_message_rates_long_form_and_fixes_without_gga(
    emulator: GpsEmulator, receiver: GpsReceiver
) -> None:
    long_form = UBXMessage("CFG", "CFG-MSG", SET, msgClass=0xF0, msgID=0x03, rateUART1=0)
    receiver.command(long_form.serialize())  # pyubx2's per-port form: GSV off on UART1
    receiver.set_message_rate("GGA", 0)
    receiver.set_message_rate("GLL", 2)  # every second epoch
    assert emulator.message_rates == {"RMC": 1, "VTG": 1, "GGA": 0, "GSA": 1, "GSV": 0, "GLL": 2}
    receiver.poll(0.1)
    fixes = list(receiver.read_fixes(count=3))
    assert [f.t_unix_s - fixes[0].t_unix_s for f in fixes] == pytest.approx([0, 1, 2])
    assert all(f.valid and math.isnan(f.alt_m) for f in fixes)  # altitude only comes in GGA
    assert all(f.num_sats == 8 for f in fixes)  # from the GSA's satellite list


def test_unsolicited_acks_are_counted_not_kept() -> None:
    """A receiver that acknowledges on its own (or a replayed capture) must not grow memory."""
    with GpsEmulator() as emu, serial.Serial(emu.port, 9600, timeout=0.05) as port:
        rx = GpsReceiver(port)
        burst = ubx.ack_bytes(True, 0x06, 0x01) * 1000
        for _ in range(100):
            rx.feed(burst)
        assert rx.stats.unsolicited_acks == 100_000
        assert len(rx._acks) <= 8
        rx.command(ubx.cfg_msg("GLL", 0))  # the awaited ACK still gets through
        assert rx.stats.acks == 1


def nav_set(name: str, rate: int) -> bytes:
    from gyrogate.sim.gps_ubx import NAV_IDS

    return ubx.frame_bytes(0x06, 0x01, bytes((0x01, NAV_IDS[name], rate)))


def test_binary_mode_nmea_off_nav_on_at_the_configured_rates(
    emulator: GpsEmulator, receiver: GpsReceiver
) -> None:
    """What gpsd does with a u-blox: NMEA off, NAV messages on (here POSLLH every 2nd epoch)."""
    for sentence in ("RMC", "VTG", "GGA", "GSA", "GSV", "GLL"):
        receiver.set_message_rate(sentence, 0)
    receiver.command(nav_set("SOL", 1))
    receiver.command(nav_set("POSLLH", 2))
    assert emulator.nav_rates["SOL"] == 1 and emulator.nav_rates["POSLLH"] == 2
    port = receiver.port
    sol_tows: list[int] = []
    llh_tows: list[int] = []
    other = bytearray()
    reader = UBXReader(port, protfilter=UBX_PROTOCOL | NMEA_PROTOCOL)
    deadline = time.monotonic() + 10.0
    while len(sol_tows) < 6 and time.monotonic() < deadline:
        raw, msg = reader.read()
        if msg is None:
            continue
        if raw[:1] == b"$":
            other += raw
        elif msg.identity == "NAV-SOL":
            sol_tows.append(msg.iTOW)
        elif msg.identity == "NAV-POSLLH":
            assert msg.lat == pytest.approx(42.6977, abs=0.01)
            llh_tows.append(msg.iTOW)
    assert len(sol_tows) == 6 and other == b""  # no NMEA once it is off
    assert set(llh_tows) <= set(sol_tows) and {b - a for a, b in itertools.pairwise(llh_tows)} == {
        2000
    }


def test_driver_reads_nmea_fixes_while_nav_messages_flow(
    emulator: GpsEmulator, receiver: GpsReceiver
) -> None:
    receiver.command(nav_set("SOL", 1))
    receiver.command(nav_set("SVINFO", 1))
    receiver.poll(0.1)
    fixes = list(receiver.read_fixes(count=3))
    assert all(f.valid for f in fixes)
    assert receiver.stats.ubx_frames >= 3 and receiver.stats.ubx_bad_checksums == 0
    assert receiver.stats.nonsense == 0 and receiver.stats.garbage_bytes == 0


def test_receiver_keeps_the_sky_of_the_latest_epoch(receiver: GpsReceiver) -> None:
    list(receiver.read_fixes(count=2))
    sky = receiver.sky
    assert sky.used == 8 and len(sky.satellites) == 11  # CruisingGps: 8 used, 3 more in view
    assert sky.hdop == pytest.approx(1.1) and sky.pdop == pytest.approx(1.76)
    assert sky.geoid_sep_m == 40.0
    assert all(s.prn > 0 and 0 <= s.elevation_deg <= 90 for s in sky.satellites)


@pytest.mark.parametrize(
    "nav",
    [
        ("DOP", "SOL", "TIMEGPS", "SVINFO"),  # what gpsd asks a u-blox 6 for
        ("POSLLH", "VELNED", "SOL", "TIMEUTC", "DOP"),
    ],
)
def test_driver_reads_fixes_from_a_receiver_in_binary_mode(
    emulator: GpsEmulator, receiver: GpsReceiver, nav: tuple[str, ...]
) -> None:
    first = receiver.read_fix()  # NMEA: also teaches the geoid separation (GGA)
    for name in nav:
        receiver.command(nav_set(name, 1))
    for sentence in ("RMC", "VTG", "GGA", "GSA", "GSV", "GLL"):
        receiver.set_message_rate(sentence, 0)
    receiver.poll(0.2)
    before = receiver.stats.sentences
    fixes = list(receiver.read_fixes(count=4))
    assert receiver.stats.sentences == before  # nothing but UBX any more
    source = CruisingGps()
    for fix in fixes:
        want = source.fix(fix.t_unix_s - T0_UNIX_S)
        assert fix.valid and fix.t_unix_s > first.t_unix_s
        assert fix.lat_deg == pytest.approx(want.lat_deg, abs=1e-6)
        assert fix.lon_deg == pytest.approx(want.lon_deg, abs=1e-6)
        assert fix.alt_m == pytest.approx(want.alt_m, abs=0.05)
        assert fix.speed_mps == pytest.approx(13.4, abs=0.02)
        assert fix.course_deg == pytest.approx(63.5, abs=0.1)
        assert fix.num_sats == 8 and fix.hdop == pytest.approx(1.1)
    times = [f.t_unix_s for f in fixes]
    assert times == sorted(times) and len(set(times)) == 4
    receiver.feed(ubx.frame_bytes(0x01, 0x06, b"\x00" * 10))  # a runt NAV-SOL
    assert receiver.stats.nav_malformed == 1
