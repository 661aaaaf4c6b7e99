"""NMEA 0183 as the u-blox 6 writes it: line framing, checksums, typed sentence deltas.

Pure code on bytes and str. `NmeaFramer` cuts an arbitrary byte stream into candidate lines;
`decode_sentence` verifies the checksum and parses one line with pynmea2 into a typed delta
(raising `NmeaError`); `NmeaDecoder` does both and counts what it drops instead of raising,
which is what a long-running reader needs.
"""

from __future__ import annotations

import datetime as dt
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import pynmea2

from gyrogate.errors import GyrogateError

KNOT_MPS = 1852.0 / 3600.0
KMH_MPS = 1.0 / 3.6

# NMEA 0183 allows 82 characters; u-blox proprietary PUBX lines are longer. Anything past this
# without a line end is noise, and the bound keeps the framer's buffer small.
DEFAULT_MAX_LINE_BYTES = 128

# Printable ASCII except '$' (which starts a new sentence).
_LINE_BODY = re.compile(rb"[\x20-\x23\x25-\x7e]*")
_SENTENCE = re.compile(r"\$([^*$]*)\*([0-9A-Fa-f]{2})")
_CR_LF = b"\r\n"


def checksum(body: str) -> int:
    """XOR of the characters between '$' and '*'."""
    value = 0
    for byte in body.encode("ascii"):
        value ^= byte
    return value


def format_sentence(body: str) -> str:
    """'$' + body + '*HH' (no line end), e.g. format_sentence('GPGSV,1,1,00')."""
    return f"${body}*{checksum(body):02X}"


def has_valid_checksum(line: str) -> bool:
    m = _SENTENCE.fullmatch(line)
    return m is not None and checksum(m.group(1)) == int(m.group(2), 16)


@dataclass(slots=True)
class NmeaStats:
    """What the NMEA layer saw and dropped (counts since construction)."""

    sentences: int = 0  # lines with a valid checksum that decoded into a delta
    bad_checksum: int = 0
    truncated: int = 0  # lines cut short (no checksum, or interrupted by '$' or binary bytes)
    overlong: int = 0
    unknown: int = 0  # valid checksum, sentence type we do not decode
    nonsense: int = 0  # valid checksum, fields that make no sense
    garbage_bytes: int = 0  # bytes outside any line (line ends excluded)
    counts_by_type: dict[str, int] = field(default_factory=dict)


class NmeaFramer:
    """Cuts a byte stream into lines from '$' to CR or LF, surviving anything.

    A line interrupted by another '$' or by a byte that is not printable ASCII (NUL, binary,
    a UBX frame) is counted as truncated; a line longer than `max_line_bytes` without an end is
    counted as overlong and its bytes as garbage. Bytes outside lines count as garbage. The
    buffer never holds more than `max_line_bytes`.

    max_line_bytes: longest accepted line including '$' (bytes), default 128.
    """

    def __init__(
        self, max_line_bytes: int = DEFAULT_MAX_LINE_BYTES, stats: NmeaStats | None = None
    ) -> None:
        self.max_line_bytes = max_line_bytes
        self.stats = stats if stats is not None else NmeaStats()
        self._partial = b""  # empty, or an unterminated line starting with '$'

    def interrupt(self) -> None:
        """Drop a partial line (the stream was interrupted, e.g. by a UBX frame)."""
        if self._partial:
            self.stats.truncated += 1
            self._partial = b""

    def feed(self, data: bytes) -> list[str]:
        buf = self._partial + bytes(data)
        self._partial = b""
        stats = self.stats
        out: list[str] = []
        i = 0
        n = len(buf)
        while i < n:
            if buf[i] != 0x24:  # '$'
                j = buf.find(b"$", i)
                stop = n if j < 0 else j
                seg = buf[i:stop]
                stats.garbage_bytes += len(seg) - seg.count(b"\r") - seg.count(b"\n")
                i = stop
                continue
            body = _LINE_BODY.match(buf, i + 1)
            k = body.end() if body is not None else i + 1  # the pattern matches b"" too
            if k - i > self.max_line_bytes:
                stats.overlong += 1
                stats.garbage_bytes += 1
                i += 1  # the rest up to the next '$' is counted as garbage
                continue
            if k == n:
                self._partial = buf[i:]
                break
            if buf[k] in _CR_LF:
                out.append(buf[i:k].decode("ascii"))
            else:
                stats.truncated += 1
            i = k
        return out


# --- typed deltas: what one sentence says about the current navigation epoch ---


@dataclass(frozen=True, slots=True)
class Rmc:
    talker: str
    time_tag: str  # the raw hhmmss.ss field ('' when the receiver has no time)
    time_of_day_s: float | None
    date: dt.date | None
    valid: bool  # status A
    lat_deg: float
    lon_deg: float
    speed_mps: float
    course_deg: float  # true; NaN when the receiver gives none
    mode: str
    kind: str = "RMC"


@dataclass(frozen=True, slots=True)
class Gga:
    talker: str
    time_tag: str
    time_of_day_s: float | None
    lat_deg: float
    lon_deg: float
    quality: int  # 0 = no fix, 1 = GPS, 2 = DGPS, 6 = dead reckoning
    num_sats: int
    hdop: float
    alt_m: float  # above mean sea level
    geoid_sep_m: float
    kind: str = "GGA"


@dataclass(frozen=True, slots=True)
class Vtg:
    talker: str
    course_deg: float
    speed_mps: float
    mode: str
    kind: str = "VTG"


@dataclass(frozen=True, slots=True)
class Gsa:
    talker: str
    mode: str  # A automatic, M manual
    fix_type: int  # 1 none, 2 2D, 3 3D
    prns: tuple[int, ...]
    pdop: float
    hdop: float
    vdop: float
    kind: str = "GSA"


@dataclass(frozen=True, slots=True)
class Satellite:
    prn: int
    elevation_deg: float
    azimuth_deg: float
    snr_dbhz: float  # NaN when not tracked


@dataclass(frozen=True, slots=True)
class Gsv:
    talker: str
    num_messages: int
    msg_num: int
    num_in_view: int
    satellites: tuple[Satellite, ...]
    kind: str = "GSV"


@dataclass(frozen=True, slots=True)
class Gll:
    talker: str
    time_tag: str
    time_of_day_s: float | None
    lat_deg: float
    lon_deg: float
    valid: bool
    mode: str
    kind: str = "GLL"


@dataclass(frozen=True, slots=True)
class Txt:
    talker: str
    num_msg: int
    msg_num: int
    msg_type: int  # 0 error, 1 warning, 2 notice, 7 user
    text: str
    kind: str = "TXT"


NmeaDelta = Rmc | Gga | Vtg | Gsa | Gsv | Gll | Txt
TIME_TAGGED = frozenset({"RMC", "GGA", "GLL"})


class NmeaError(GyrogateError, ValueError):
    """A line that does not decode; the subclass says why."""


class BadChecksum(NmeaError):
    pass


class Truncated(NmeaError):
    pass


class UnknownSentence(NmeaError):
    pass


class Nonsense(NmeaError):
    pass


# --- field conversions (raise Nonsense) ---


def _float(value: object) -> float:
    if value is None or value == "":
        return math.nan
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise Nonsense(f"not a number: {value!r}") from exc
    if not math.isfinite(x):
        raise Nonsense(f"not a finite number: {value!r}")
    return x


def _int(value: object, default: int = 0) -> int:
    if value is None or value == "":
        return default
    text = str(value)
    if not text.isdigit():
        raise Nonsense(f"not an integer: {value!r}")
    return int(text)


def _coordinate(value: str | None, hemisphere: str | None, max_deg: float) -> float:
    """'ddmm.mmmmm' / 'dddmm.mmmmm' plus N/S/E/W into signed degrees."""
    if not value:
        return math.nan
    x = _float(value)
    degrees = math.floor(x / 100.0)
    minutes = x - 100.0 * degrees
    if x < 0 or minutes >= 60.0 or degrees > max_deg:
        raise Nonsense(f"bad coordinate {value!r}")
    deg = degrees + minutes / 60.0
    if deg > max_deg:
        raise Nonsense(f"bad coordinate {value!r}")
    if hemisphere in ("N", "E"):
        return deg
    if hemisphere in ("S", "W"):
        return -deg
    raise Nonsense(f"bad hemisphere {hemisphere!r}")


def _time_of_day(tag: str) -> float | None:
    if not tag:
        return None
    if len(tag) < 6 or not tag[:6].isdigit():
        raise Nonsense(f"bad time {tag!r}")
    hh, mm = int(tag[0:2]), int(tag[2:4])
    ss = _float(tag[4:])
    if hh > 23 or mm > 59 or not 0 <= ss < 61:
        raise Nonsense(f"bad time {tag!r}")
    return hh * 3600.0 + mm * 60.0 + ss


def _date(tag: str) -> dt.date | None:
    if not tag:
        return None
    if len(tag) != 6 or not tag.isdigit():
        raise Nonsense(f"bad date {tag!r}")
    dd, mo, yy = int(tag[0:2]), int(tag[2:4]), int(tag[4:6])
    try:
        return dt.date(2000 + yy if yy < 80 else 1900 + yy, mo, dd)
    except ValueError as exc:
        raise Nonsense(f"bad date {tag!r}") from exc


def _course(value: object) -> float:
    x = _float(value)
    if not math.isnan(x) and not 0.0 <= x <= 360.0:
        raise Nonsense(f"bad course {value!r}")
    return x % 360.0 if not math.isnan(x) else x


def _speed(value: object, scale: float) -> float:
    x = _float(value)
    if x < 0:
        raise Nonsense(f"negative speed {value!r}")
    return x * scale


# --- sentence decoders (fields as the raw strings pynmea2 split them into) ---


def _raw(msg: pynmea2.NMEASentence, index: int) -> str:
    return msg.data[index] if index < len(msg.data) else ""


def _rmc(talker: str, msg: pynmea2.NMEASentence) -> Rmc:
    tag = _raw(msg, 0)
    return Rmc(
        talker=talker,
        time_tag=tag,
        time_of_day_s=_time_of_day(tag),
        date=_date(_raw(msg, 8)),
        valid=_raw(msg, 1) == "A",
        lat_deg=_coordinate(_raw(msg, 2), _raw(msg, 3), 90.0),
        lon_deg=_coordinate(_raw(msg, 4), _raw(msg, 5), 180.0),
        speed_mps=_speed(_raw(msg, 6), KNOT_MPS),
        course_deg=_course(_raw(msg, 7)),
        mode=_raw(msg, 11),
    )


def _gga(talker: str, msg: pynmea2.NMEASentence) -> Gga:
    tag = _raw(msg, 0)
    return Gga(
        talker=talker,
        time_tag=tag,
        time_of_day_s=_time_of_day(tag),
        lat_deg=_coordinate(_raw(msg, 1), _raw(msg, 2), 90.0),
        lon_deg=_coordinate(_raw(msg, 3), _raw(msg, 4), 180.0),
        quality=_int(_raw(msg, 5)),
        num_sats=_int(_raw(msg, 6)),
        hdop=_float(_raw(msg, 7)),
        alt_m=_float(_raw(msg, 8)),
        geoid_sep_m=_float(_raw(msg, 10)),
    )


def _vtg(talker: str, msg: pynmea2.NMEASentence) -> Vtg:
    speed = _speed(_raw(msg, 4), KNOT_MPS)
    if math.isnan(speed):
        speed = _speed(_raw(msg, 6), KMH_MPS)
    return Vtg(talker=talker, course_deg=_course(_raw(msg, 0)), speed_mps=speed, mode=_raw(msg, 8))


def _gsa(talker: str, msg: pynmea2.NMEASentence) -> Gsa:
    prns = tuple(_int(_raw(msg, i)) for i in range(2, 14) if _raw(msg, i))
    return Gsa(
        talker=talker,
        mode=_raw(msg, 0),
        fix_type=_int(_raw(msg, 1), default=1),
        prns=prns,
        pdop=_float(_raw(msg, 14)),
        hdop=_float(_raw(msg, 15)),
        vdop=_float(_raw(msg, 16)),
    )


def _gsv(talker: str, msg: pynmea2.NMEASentence) -> Gsv:
    sats = []
    for base in range(3, len(msg.data) - 3, 4):
        if not _raw(msg, base):
            continue
        sats.append(
            Satellite(
                prn=_int(_raw(msg, base)),
                elevation_deg=_float(_raw(msg, base + 1)),
                azimuth_deg=_float(_raw(msg, base + 2)),
                snr_dbhz=_float(_raw(msg, base + 3)),
            )
        )
    num_messages, msg_num = _int(_raw(msg, 0)), _int(_raw(msg, 1))
    if not 1 <= msg_num <= num_messages:
        raise Nonsense(f"GSV message {msg_num} of {num_messages}")
    return Gsv(talker, num_messages, msg_num, _int(_raw(msg, 2)), tuple(sats))


def _gll(talker: str, msg: pynmea2.NMEASentence) -> Gll:
    tag = _raw(msg, 4)
    return Gll(
        talker=talker,
        time_tag=tag,
        time_of_day_s=_time_of_day(tag),
        lat_deg=_coordinate(_raw(msg, 0), _raw(msg, 1), 90.0),
        lon_deg=_coordinate(_raw(msg, 2), _raw(msg, 3), 180.0),
        valid=_raw(msg, 5) == "A",
        mode=_raw(msg, 6),
    )


def _txt(talker: str, msg: pynmea2.NMEASentence) -> Txt:
    return Txt(
        talker=talker,
        num_msg=_int(_raw(msg, 0)),
        msg_num=_int(_raw(msg, 1)),
        msg_type=_int(_raw(msg, 2)),
        text=_raw(msg, 3),
    )


_DECODERS: dict[str, Callable[[str, pynmea2.NMEASentence], NmeaDelta]] = {
    "RMC": _rmc,
    "GGA": _gga,
    "VTG": _vtg,
    "GSA": _gsa,
    "GSV": _gsv,
    "GLL": _gll,
    "TXT": _txt,
}


def decode_sentence(line: str) -> NmeaDelta:
    """Verify and decode one line ('$...*HH', no line end) into a typed delta.

    Raises Truncated (no '*HH'), BadChecksum, UnknownSentence or Nonsense.
    """
    star = line.rfind("*")
    if star < 0 or len(line) - star < 3:
        raise Truncated(f"no checksum: {line[:40]!r}")
    m = _SENTENCE.fullmatch(line)
    if m is None:
        raise Nonsense(f"malformed sentence: {line[:40]!r}")
    body = m.group(1)
    if checksum(body) != int(m.group(2), 16):
        raise BadChecksum(f"checksum {m.group(2)} != {checksum(body):02X}: {line[:40]!r}")
    address = body.split(",", 1)[0]
    kind = address[2:]
    decoder = _DECODERS.get(kind) if len(address) == 5 and address.isalnum() else None
    if decoder is None:
        raise UnknownSentence(f"sentence type {address!r}")
    try:
        msg = pynmea2.parse(line, check=False)
        return decoder(address[:2], msg)
    except NmeaError:
        raise
    except Exception as exc:  # pynmea2 raises many kinds on odd input; all mean nonsense
        raise Nonsense(f"{type(exc).__name__}: {exc}") from exc


class NmeaDecoder:
    """Bytes in, typed deltas out; everything bad is counted in `stats` and dropped."""

    def __init__(
        self, max_line_bytes: int = DEFAULT_MAX_LINE_BYTES, stats: NmeaStats | None = None
    ) -> None:
        self.stats = stats if stats is not None else NmeaStats()
        self.framer = NmeaFramer(max_line_bytes, self.stats)
        self.last_error: NmeaError | None = None

    def feed(self, data: bytes) -> list[NmeaDelta]:
        out = []
        for line in self.framer.feed(data):
            delta = self.decode_line(line)
            if delta is not None:
                out.append(delta)
        return out

    def decode_line(self, line: str) -> NmeaDelta | None:
        stats = self.stats
        try:
            delta = decode_sentence(line)
        except Truncated as exc:
            stats.truncated += 1
            self.last_error = exc
            return None
        except BadChecksum as exc:
            stats.bad_checksum += 1
            self.last_error = exc
            return None
        except UnknownSentence as exc:
            stats.unknown += 1
            self.last_error = exc
            return None
        except Nonsense as exc:
            stats.nonsense += 1
            self.last_error = exc
            return None
        stats.sentences += 1
        stats.counts_by_type[delta.kind] = stats.counts_by_type.get(delta.kind, 0) + 1
        return delta
