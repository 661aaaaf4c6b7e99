"""The UBX side of a u-blox 6 (LEA-6S, firmware 7.03): configuration and NAV messages.

Pure code, no I/O: `Ublox6Config` holds what the receiver is configured to do and answers
each UBX frame it receives (`handle`); `nav_frames` encodes one epoch's UBX-NAV messages from
a `GpsFix` and the sky. The GPS emulator (`gyrogate.sim.gps`) puts the bytes on the pty.

What the receiver does, after the u-blox 6 Receiver Description (protocol 13), as far as the
emulator goes:
- Messages of class CFG are answered ACK-ACK when understood and applied, ACK-NAK otherwise
  (unknown CFG id, wrong length, a value out of range, a CFG-MSG for a message this receiver
  does not have, such as NAV-PVT, NAV-SAT or NAV-EOE of later generations). A poll (the
  zero- or short-length form) is answered with the current configuration, then ACK-ACK.
- MON-VER polled: swVersion "7.03 (45969)", hwVersion "00040007", romVersion (30 bytes
  each, NUL padded; gpsd reads the romVersion as the first extension).
- Other classes are not acknowledged; an unknown poll is ignored.
- CFG-MSG sets the output rate of one message per port (the 3-byte form: the port the
  command came in on, here UART1; the 8-byte form: DDC, UART1, UART2, USB, SPI, reserved).
  Supported outputs: the NMEA sentences the emulator writes and NAV-POSECEF, -POSLLH,
  -STATUS, -DOP, -SOL, -VELECEF, -VELNED, -TIMEGPS, -TIMEUTC, -SVINFO.
- CFG-PRT (20 bytes) sets UART1's baud (applied after the ACK has left), 8N1 only, and the
  in/out protocol masks (UBX, NMEA; RTCM in): a port without NMEA out writes no sentences,
  one without UBX out no NAV messages and no acknowledgements, one without UBX in ignores
  UBX frames. Other port ids are NAKed (the emulator has only UART1).
- CFG-RATE (measurement period >= 200 ms, navRate 1, timeRef UTC or GPS), CFG-NAV5 (mask
  applied field by field; dynamic model and fix mode checked), CFG-SBAS (stored), CFG-CFG
  (acknowledged, nothing kept across a restart).

Error estimates (hAcc, vAcc, pAcc, sAcc, cAcc) come from the DOPs times a user range error of
`UERE_M`; the DOPs from the fix's HDOP with the fixed constellation geometry of `dops`.
"""

from __future__ import annotations

import datetime as dt
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field

from pyubx2 import GET, UBXMessage

from gyrogate.drivers.gps import ubx
from gyrogate.drivers.gps.ubx_nav import CLASS_NAV, DEFAULT_LEAP_S, GPS_EPOCH_UNIX_S
from gyrogate.records import GpsFix
from gyrogate.sim.gps_sentences import DEFAULT_GEOID_SEP_M, SkySatellite, dops

CLASS_MON = 0x0A
ID_MON_VER = 0x04
ID_CFG_NAV5 = 0x24
ID_CFG_SBAS = 0x16

MIN_MEAS_RATE_MS = 200  # 5 Hz, the u-blox 6 limit

SW_VERSION = "7.03 (45969)"
HW_VERSION = "00040007"
ROM_VERSION = "7.03 (45969)"

LEAP_SECONDS = DEFAULT_LEAP_S  # GPS - UTC since 2017-01-01
UERE_M = 2.5  # user equivalent range error behind the accuracy estimates (m, 1 sigma)
SPEED_ACC_MPS = 0.15
TIME_ACC_NS = 20

# NAV messages of the u-blox 6 the emulator writes, by id, in the order they leave the port.
NAV_IDS: dict[str, int] = {
    "POSECEF": 0x01,
    "POSLLH": 0x02,
    "STATUS": 0x03,
    "DOP": 0x04,
    "SOL": 0x06,
    "VELECEF": 0x11,
    "VELNED": 0x12,
    "TIMEGPS": 0x20,
    "TIMEUTC": 0x21,
    "SVINFO": 0x30,
}
_NAV_NAMES = {v: k for k, v in NAV_IDS.items()}

# CFG-MSG rate slots: DDC, UART1, UART2, USB, SPI, reserved.
N_PORT_SLOTS = 6
UART1_SLOT = 1

# Protocol mask bits the u-blox 6 knows (in: UBX, NMEA, RTCM 2; out: UBX, NMEA).
IN_PROTO_BITS = ubx.PROTO_UBX | ubx.PROTO_NMEA | 0x04
OUT_PROTO_BITS = ubx.PROTO_UBX | ubx.PROTO_NMEA
DEFAULT_PROTO = ubx.PROTO_UBX | ubx.PROTO_NMEA

DYN_MODELS = (0, 2, 3, 4, 5, 6, 7, 8)  # portable, stationary, pedestrian, automotive, ...
# CFG-NAV5 factory settings: portable, auto 2D/3D, 5 deg elevation mask, PDOP/TDOP 25,
# position/time accuracy masks 100 m / 300 m, DGPS timeout 60 s.
DEFAULT_NAV5 = struct.pack(
    "<HBBiIbBHHHHBB12x", 0xFFFF, 0, 3, 0, 10000, 5, 0, 250, 250, 100, 300, 0, 60
)
# CFG-SBAS factory settings: enabled, ranging + corrections + integrity, up to 3 channels,
# automatic PRN scan.
DEFAULT_SBAS = bytes((0x01, 0x07, 3, 0)) + struct.pack("<I", 0)


@dataclass(slots=True)
class Reply:
    """What the receiver does with one command: `frames` to send (the answer to a poll,
    then the acknowledgement), a new UART baud to apply once they have left, and whether
    the navigation period changed."""

    frames: list[bytes] = field(default_factory=list)
    acked: bool | None = None  # None: not a CFG message, no acknowledgement
    new_baud: int | None = None
    period_changed: bool = False


def _nmea_ids() -> dict[int, str]:
    return {v: k for k, v in ubx.NMEA_MSG_IDS.items()}


class Ublox6Config:
    """The receiver's configuration (UART1) and its answers to UBX commands.

    nmea_outputs: the NMEA sentences the emulator can write (their CFG-MSG is supported);
    each starts at rate 1 when it is in `nmea_defaults`, else off.
    off_only: sentences the receiver has but the emulator does not write: off at power-up,
    CFG-MSG accepted only to keep them off.
    """

    def __init__(
        self,
        nmea_outputs: Sequence[str],
        nmea_defaults: Sequence[str],
        off_only: Sequence[str] = (),
        *,
        baud: int = 9600,
        meas_rate_ms: int = 1000,
    ) -> None:
        nmea_ids = ubx.NMEA_MSG_IDS
        self.rates: dict[tuple[int, int], list[int]] = {}
        for name in (*nmea_outputs, *off_only):
            on = 1 if name in nmea_defaults else 0
            self.rates[(ubx.CLASS_NMEA_STD, nmea_ids[name])] = [on] * N_PORT_SLOTS
        self._off_only = {(ubx.CLASS_NMEA_STD, nmea_ids[name]) for name in off_only}
        for msg_id in NAV_IDS.values():
            self.rates[(CLASS_NAV, msg_id)] = [0] * N_PORT_SLOTS
        self.baud = baud
        self.mode = ubx.MODE_8N1 | 0x10  # with the reserved bit the receiver reports set
        self.in_proto = DEFAULT_PROTO
        self.out_proto = DEFAULT_PROTO
        self.meas_rate_ms = meas_rate_ms
        self.nav_rate = 1
        self.time_ref = 1
        self.nav5 = bytearray(DEFAULT_NAV5)
        self.sbas = bytes(DEFAULT_SBAS)
        self.ignored = 0  # frames of other classes the receiver does not answer

    # --- what is on ---

    def rate(self, msg_class: int, msg_id: int) -> int:
        """Output every n epochs on UART1 (0: off)."""
        slots = self.rates.get((msg_class, msg_id))
        return slots[UART1_SLOT] if slots else 0

    def nmea_rates(self) -> dict[str, int]:
        names = _nmea_ids()
        return {
            names[i]: slots[UART1_SLOT]
            for (c, i), slots in self.rates.items()
            if c == ubx.CLASS_NMEA_STD
        }

    def nav_rates(self) -> dict[str, int]:
        return {name: self.rate(CLASS_NAV, i) for name, i in NAV_IDS.items()}

    @property
    def nmea_out(self) -> bool:
        return bool(self.out_proto & ubx.PROTO_NMEA)

    @property
    def ubx_out(self) -> bool:
        return bool(self.out_proto & ubx.PROTO_UBX)

    @property
    def ubx_in(self) -> bool:
        return bool(self.in_proto & ubx.PROTO_UBX)

    # --- commands ---

    def handle(self, frame: ubx.UbxFrame) -> Reply:
        """Apply one checksum-verified frame; the reply says what to send back."""
        reply = Reply()
        ubx_out = self.ubx_out  # as before the command: a change applies to what follows
        if not self.ubx_in:
            self.ignored += 1
            return reply
        key = (frame.msg_class, frame.msg_id)
        if key == (CLASS_MON, ID_MON_VER) and not frame.payload:
            reply.frames.append(mon_ver())
            return reply
        if frame.msg_class != ubx.CLASS_CFG:
            self.ignored += 1
            return reply
        handler = {
            ubx.ID_CFG_PRT: self._cfg_prt,
            ubx.ID_CFG_MSG: self._cfg_msg,
            ubx.ID_CFG_RATE: self._cfg_rate,
            ubx.ID_CFG_CFG: self._cfg_cfg,
            ID_CFG_NAV5: self._cfg_nav5,
            ID_CFG_SBAS: self._cfg_sbas,
        }.get(frame.msg_id)
        answer: bytes | None = None
        ok = False
        if handler is not None:
            ok, answer = handler(frame.payload, reply)
        if answer is not None:
            reply.frames.append(ubx.frame_bytes(ubx.CLASS_CFG, frame.msg_id, answer))
        reply.acked = ok
        if ubx_out:
            reply.frames.append(ubx.ack_bytes(ok, ubx.CLASS_CFG, frame.msg_id))
        else:
            reply.frames.clear()  # answers and acknowledgements are UBX output
        return reply

    def _prt_payload(self) -> bytes:
        return struct.pack(
            "<BBHIIHHHH",
            ubx.UART1_PORT_ID,
            0,
            0,
            self.mode,
            self.baud,
            self.in_proto,
            self.out_proto,
            0,
            0,
        )

    def _cfg_prt(self, p: bytes, reply: Reply) -> tuple[bool, bytes | None]:
        if len(p) == 0 or (len(p) == 1 and p[0] == ubx.UART1_PORT_ID):
            return True, self._prt_payload()
        if len(p) != 20:
            return False, None
        port_id, _, _, mode, baud, in_proto, out_proto = struct.unpack_from("<BBHIIHH", p)
        char_len, parity, stop_bits = (mode >> 6) & 3, (mode >> 9) & 7, (mode >> 12) & 3
        if (
            port_id != ubx.UART1_PORT_ID
            or baud not in ubx.STANDARD_BAUDS
            or (char_len, stop_bits) != (3, 0)
            or parity not in (4, 5)
        ):
            return False, None
        self.mode = mode
        self.in_proto = in_proto & IN_PROTO_BITS
        self.out_proto = out_proto & OUT_PROTO_BITS
        if baud != self.baud:
            reply.new_baud = baud  # the emulator switches once the ACK has left
            self.baud = baud
        return True, None

    def _cfg_msg(self, p: bytes, reply: Reply) -> tuple[bool, bytes | None]:
        if len(p) not in (2, 3, 8):
            return False, None
        slots = self.rates.get((p[0], p[1]))
        if slots is None:
            return False, None
        if len(p) == 2:
            return True, bytes(p[:2]) + bytes(slots)
        if (p[0], p[1]) in self._off_only and any(p[2:]):
            return False, None
        if len(p) == 3:
            slots[UART1_SLOT] = p[2]
        else:
            slots[:] = list(p[2:8])
        return True, None

    def _cfg_rate(self, p: bytes, reply: Reply) -> tuple[bool, bytes | None]:
        if not p:
            return True, struct.pack("<HHH", self.meas_rate_ms, self.nav_rate, self.time_ref)
        if len(p) != 6:
            return False, None
        meas_ms, nav_rate, time_ref = struct.unpack("<HHH", p)
        if meas_ms < MIN_MEAS_RATE_MS or nav_rate != 1 or time_ref not in (0, 1):
            return False, None
        reply.period_changed = meas_ms != self.meas_rate_ms
        self.meas_rate_ms, self.nav_rate, self.time_ref = meas_ms, nav_rate, time_ref
        return True, None

    def _cfg_cfg(self, p: bytes, reply: Reply) -> tuple[bool, bytes | None]:
        return len(p) in (12, 13), None

    def _cfg_nav5(self, p: bytes, reply: Reply) -> tuple[bool, bytes | None]:
        if not p:
            return True, bytes(self.nav5)
        if len(p) != 36:
            return False, None
        mask = struct.unpack_from("<H", p)[0]
        dyn, fix_mode = p[2], p[3]
        if (mask & 0x01 and dyn not in DYN_MODELS) or (mask & 0x04 and fix_mode not in (1, 2, 3)):
            return False, None
        # Each mask bit names the bytes of the fields it applies.
        spans = {
            0x01: (2, 3),
            0x02: (12, 13),
            0x04: (3, 4, 4, 12),
            0x08: (13, 14),
            0x10: (14, 16, 18, 20),
            0x20: (16, 18, 20, 22),
            0x40: (22, 23),
            0x80: (23, 24),
        }
        for bit, edges in spans.items():
            if mask & bit:
                for start, end in zip(edges[::2], edges[1::2], strict=True):
                    self.nav5[start:end] = p[start:end]
        return True, None

    def _cfg_sbas(self, p: bytes, reply: Reply) -> tuple[bool, bytes | None]:
        if not p:
            return True, self.sbas
        if len(p) != 8 or p[2] > 3:
            return False, None
        self.sbas = bytes(p)
        return True, None


def mon_ver() -> bytes:
    """MON-VER as a ROM-based u-blox 6 answers it."""
    payload = (
        SW_VERSION.encode().ljust(30, b"\0")
        + HW_VERSION.encode().ljust(10, b"\0")
        + ROM_VERSION.encode().ljust(30, b"\0")
    )
    return ubx.frame_bytes(CLASS_MON, ID_MON_VER, payload)


# --- navigation messages ----------------------------------------------------------------

_WGS84_A_M = 6_378_137.0
_WGS84_E2 = 6.694_379_990_14e-3


def ecef(lat_deg: float, lon_deg: float, height_m: float) -> tuple[float, float, float]:
    """WGS-84 geodetic to Earth-centred, Earth-fixed coordinates (m)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = _WGS84_A_M / math.sqrt(1.0 - _WGS84_E2 * math.sin(lat) ** 2)
    return (
        (n + height_m) * math.cos(lat) * math.cos(lon),
        (n + height_m) * math.cos(lat) * math.sin(lon),
        (n * (1.0 - _WGS84_E2) + height_m) * math.sin(lat),
    )


def ned_to_ecef(
    lat_deg: float, lon_deg: float, north: float, east: float, down: float
) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return (
        -sl * co * north - so * east - cl * co * down,
        -sl * so * north + co * east - cl * so * down,
        cl * north - sl * down,
    )


@dataclass(frozen=True, slots=True)
class GpsTime:
    week: int
    itow_ms: int
    ftow_ns: int  # iTOW + fTOW is the exact time of week

    @classmethod
    def of_unix(cls, t_unix_s: float) -> GpsTime:
        gps_s = t_unix_s - GPS_EPOCH_UNIX_S + LEAP_SECONDS
        week, tow_s = divmod(gps_s, 604_800.0)
        itow_ms = round(tow_s * 1000.0)
        ftow_ns = round((tow_s * 1000.0 - itow_ms) * 1e6)
        return cls(int(week), int(itow_ms) % 604_800_000, int(ftow_ns))


@dataclass(frozen=True, slots=True)
class NavInput:
    """One epoch as the receiver sees it: the fix, the sky, the vertical speed."""

    fix: GpsFix
    sky: Sequence[SkySatellite]
    climb_mps: float = 0.0
    geoid_sep_m: float = DEFAULT_GEOID_SEP_M
    has_time: bool = True
    msss: int = 0  # ms since start-up


def _has_fix(fix: GpsFix) -> bool:
    return fix.valid and math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)


def _mm(value_m: float) -> int:
    return round(value_m * 1000.0)


def _cm(value: float) -> int:
    return round(value * 100.0)


class _Epoch:
    """The quantities every NAV message of one epoch shares."""

    def __init__(self, nav: NavInput) -> None:
        fix = self.fix = nav.fix
        self.nav = nav
        self.ok = _has_fix(fix)
        self.three_d = self.ok and math.isfinite(fix.alt_m)
        self.time = GpsTime.of_unix(fix.t_unix_s)
        self.has_time = nav.has_time and math.isfinite(fix.t_unix_s)
        self.gps_fix = (3 if self.three_d else 2) if self.ok else 0
        hdop = fix.hdop if math.isfinite(fix.hdop) else 1.0
        self.d = dops(hdop if self.ok else math.nan)
        self.h_acc_m = self.d.hdop * UERE_M if self.ok else 4_294_967.0
        self.v_acc_m = self.d.vdop * UERE_M if self.three_d else 4_294_967.0
        self.p_acc_m = self.d.pdop * UERE_M if self.ok else 4_294_967.0
        if self.ok:
            alt = fix.alt_m if self.three_d else 0.0
            self.lat, self.lon = fix.lat_deg, fix.lon_deg
            self.hmsl_m = alt
            self.height_m = alt + nav.geoid_sep_m
            speed = fix.speed_mps if math.isfinite(fix.speed_mps) else 0.0
            course = fix.course_deg if math.isfinite(fix.course_deg) else 0.0
            self.course_deg = course % 360.0
            self.vn = speed * math.cos(math.radians(course))
            self.ve = speed * math.sin(math.radians(course))
            self.vd = -nav.climb_mps if self.three_d else 0.0
            self.gspeed = speed
        else:
            self.lat = self.lon = self.hmsl_m = self.height_m = 0.0
            self.course_deg = self.vn = self.ve = self.vd = self.gspeed = 0.0
        self.pos_ecef = ecef(self.lat, self.lon, self.height_m) if self.ok else (0.0,) * 3
        self.vel_ecef = (
            ned_to_ecef(self.lat, self.lon, self.vn, self.ve, self.vd) if self.ok else (0.0,) * 3
        )
        self.flags = {
            "gpsfixOK": int(self.ok),
            "wknSet": int(self.has_time),
            "towSet": int(self.has_time),
        }

    def msg(self, name: str, **fields: object) -> bytes:
        return UBXMessage("NAV", f"NAV-{name}", GET, iTOW=self.time.itow_ms, **fields).serialize()


def _posecef(e: _Epoch) -> bytes:
    x, y, z = (_cm(v) for v in e.pos_ecef)
    return e.msg("POSECEF", ecefX=x, ecefY=y, ecefZ=z, pAcc=_cm(e.p_acc_m))


def _posllh(e: _Epoch) -> bytes:
    return e.msg(
        "POSLLH",
        lon=e.lon,
        lat=e.lat,
        height=_mm(e.height_m),
        hMSL=_mm(e.hmsl_m),
        hAcc=_mm(e.h_acc_m),
        vAcc=_mm(e.v_acc_m),
    )


def _status(e: _Epoch) -> bytes:
    return e.msg(
        "STATUS",
        gpsFix=e.gps_fix,
        gpsFixOk=e.flags["gpsfixOK"],
        wknSet=e.flags["wknSet"],
        towSet=e.flags["towSet"],
        ttff=min(e.nav.msss, 30_000) if e.ok else 0,
        msss=e.nav.msss,
    )


def _dop(e: _Epoch) -> bytes:
    d = e.d
    return e.msg(
        "DOP",
        gDOP=d.gdop,
        pDOP=d.pdop,
        tDOP=d.tdop,
        vDOP=d.vdop,
        hDOP=d.hdop,
        nDOP=d.ndop,
        eDOP=d.edop,
    )


def _sol(e: _Epoch) -> bytes:
    x, y, z = (_cm(v) for v in e.pos_ecef)
    vx, vy, vz = (_cm(v) for v in e.vel_ecef)
    return e.msg(
        "SOL",
        fTOW=e.time.ftow_ns,
        week=e.time.week,
        gpsFix=e.gps_fix,
        **e.flags,
        ecefX=x,
        ecefY=y,
        ecefZ=z,
        pAcc=_cm(e.p_acc_m),
        ecefVX=vx,
        ecefVY=vy,
        ecefVZ=vz,
        sAcc=_cm(SPEED_ACC_MPS),
        pDOP=e.d.pdop,
        numSV=e.fix.num_sats if e.ok else 0,
    )


def _velecef(e: _Epoch) -> bytes:
    vx, vy, vz = (_cm(v) for v in e.vel_ecef)
    return e.msg("VELECEF", ecefVX=vx, ecefVY=vy, ecefVZ=vz, sAcc=_cm(SPEED_ACC_MPS))


def _velned(e: _Epoch) -> bytes:
    speed3d = math.sqrt(e.vn**2 + e.ve**2 + e.vd**2)
    course_acc_deg = min(180.0, math.degrees(SPEED_ACC_MPS / e.gspeed)) if e.gspeed > 0.0 else 180.0
    return e.msg(
        "VELNED",
        velN=_cm(e.vn),
        velE=_cm(e.ve),
        velD=_cm(e.vd),
        speed=_cm(speed3d),
        gSpeed=_cm(e.gspeed),
        heading=e.course_deg,
        sAcc=_cm(SPEED_ACC_MPS),
        cAcc=course_acc_deg,
    )


def _timegps(e: _Epoch) -> bytes:
    return e.msg(
        "TIMEGPS",
        fTOW=e.time.ftow_ns,
        week=e.time.week,
        leapS=LEAP_SECONDS,
        towValid=int(e.has_time),
        weekValid=int(e.has_time),
        leapSValid=int(e.has_time),
        tAcc=TIME_ACC_NS if e.has_time else 0xFFFFFFFF,
    )


def _timeutc(e: _Epoch) -> bytes:
    fields: dict[str, object] = {}
    if e.has_time:
        ms = round(e.fix.t_unix_s * 1000.0)
        moment = dt.datetime.fromtimestamp(ms // 1000, tz=dt.UTC)
        fields = {
            "nano": (ms % 1000) * 1_000_000,
            "year": moment.year,
            "month": moment.month,
            "day": moment.day,
            "hour": moment.hour,
            "min": moment.minute,
            "sec": moment.second,
            "validTOW": 1,
            "validWKN": 1,
            "validUTC": 1,
        }
    return e.msg("TIMEUTC", tAcc=TIME_ACC_NS if e.has_time else 0xFFFFFFFF, **fields)


def _svinfo(e: _Epoch) -> bytes:
    fields: dict[str, object] = {"numCh": len(e.nav.sky), "chipGen": 1}  # 1: u-blox 6
    for i, sat in enumerate(e.nav.sky, start=1):
        tracked = sat.snr_dbhz is not None
        fields.update(
            {
                f"chn_{i:02d}": i - 1,
                f"svid_{i:02d}": sat.prn,
                f"svUsed_{i:02d}": int(sat.used and e.ok),
                f"orbitAvail_{i:02d}": 1,
                f"orbitEph_{i:02d}": int(tracked),
                f"qualityInd_{i:02d}": (7 if sat.used else 4) if tracked else 1,
                f"cno_{i:02d}": sat.snr_dbhz or 0,
                f"elev_{i:02d}": sat.elevation_deg,
                f"azim_{i:02d}": sat.azimuth_deg,
                f"prRes_{i:02d}": 0,
            }
        )
    return e.msg("SVINFO", **fields)


_ENCODERS = {
    "POSECEF": _posecef,
    "POSLLH": _posllh,
    "STATUS": _status,
    "DOP": _dop,
    "SOL": _sol,
    "VELECEF": _velecef,
    "VELNED": _velned,
    "TIMEGPS": _timegps,
    "TIMEUTC": _timeutc,
    "SVINFO": _svinfo,
}


def nav_frames(nav: NavInput, names: Sequence[str]) -> list[bytes]:
    """The serialized NAV messages `names` (keys of NAV_IDS) of one epoch, in id order."""
    if not names:
        return []
    epoch = _Epoch(nav)
    ordered = sorted(names, key=NAV_IDS.__getitem__)
    return [_ENCODERS[name](epoch) for name in ordered]


def nav_name(msg_id: int) -> str | None:
    return _NAV_NAMES.get(msg_id)
