"""AT command codec for the u-blox LEON-G100: pure functions on bytes, no I/O.

The modem's output is a byte stream of CR LF framed lines, with two exceptions the framer
must know about: the `@` prompt of AT+USOWR (no line ending follows it), and the payload of
`+USORD: <s>,<len>,"<data>"`, which is `len` raw bytes that may contain quotes, CR, LF or
NUL and therefore must be sliced by length, not split into lines.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum

from gyrogate.errors import GyrogateError

FINAL_OK = "OK"
FINAL_ERROR = "ERROR"
CME_ERROR = "+CME ERROR:"
CMS_ERROR = "+CMS ERROR:"
WRITE_PROMPT = b"@"

# Unsolicited result codes: dispatched whenever they arrive, even while a command runs.
URC_PREFIXES = (
    "+UUSORD:",
    "+UUSORF:",
    "+UUSOCL:",
    "+UUPSDD:",
    "+UUPSDA:",
    "+CREG:",
    "+CGREG:",
    "+UUSOLI:",
    "RING",
)
MAX_LINE_BYTES = 2048
MAX_WRITE_BYTES = 1024
MAX_READ_BYTES = 1024  # AT+USORD/USORF return at most this many bytes (LEON-G100)


class LineKind(Enum):
    FINAL_OK = "ok"
    FINAL_ERROR = "error"
    INFO = "info"  # intermediate response of the command in flight
    URC = "urc"
    PROMPT = "prompt"
    DATA = "data"  # the length-sliced payload of +USORD


@dataclass(frozen=True, slots=True)
class Line:
    kind: LineKind
    text: str
    data: bytes = b""


def classify(text: str, command_in_flight: str | None) -> LineKind:
    """Kind of one response line.

    +CREG:/+CGREG: are URCs only when no AT+CREG?/AT+CGREG? is in flight: the same text
    is then the command's answer.
    """
    if text == FINAL_OK:
        return LineKind.FINAL_OK
    if text in (FINAL_ERROR, "NO CARRIER") or text.startswith((CME_ERROR, CMS_ERROR)):
        return LineKind.FINAL_ERROR
    if text.startswith(URC_PREFIXES) or text == "RING":
        prefix = text.split(":", 1)[0]
        if command_in_flight and command_in_flight.upper().startswith(f"AT{prefix}"):
            return LineKind.INFO
        return LineKind.URC
    return LineKind.INFO


_USORD_HEAD = re.compile(rb"\+USORD: *(\d+),(\d+),\"")
_USORF_HEAD = re.compile(rb"\+USORF: *(\d+),\"([0-9.]+)\",(\d+),(\d+),\"")


class ResponseFramer:
    """Splits the modem's byte stream into Lines; feed() any chunking of the stream.

    Bytes of an over-long line (no CR LF within MAX_LINE_BYTES) are dropped and counted in
    `garbage_bytes`, so a babbling modem cannot grow the buffer without bound.

    Replies that cannot be what the modem sends are dropped and counted in `malformed`, the
    last one kept in `last_malformed` (bytes, for the log): a +USORD/+USORF header announcing
    more than MAX_READ_BYTES (the socket API never returns more, so the length is corrupt and
    waiting for it would swallow every later reply as payload) and a payload not followed by
    its closing quote. `resync()` drops a half-received reply: after a timeout nothing of it
    can be trusted, and a stale payload header must not eat the next command's answer.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.command_in_flight: str | None = None
        self.expect_prompt = False
        self.garbage_bytes = 0
        self.malformed = 0
        self.last_malformed = b""

    def feed(self, chunk: bytes) -> list[Line]:
        self._buf += chunk
        out: list[Line] = []
        while True:
            line = self._next()
            if line is None:
                break
            out.append(line)
        if len(self._buf) > MAX_LINE_BYTES:
            self.garbage_bytes += len(self._buf)
            self._buf.clear()
        return out

    def begin(self, command: str) -> None:
        """A new command goes out: a payload still awaited belongs to no command any more."""
        if self._payload_head() is not None:
            self._malformed(bytes(self._buf))
            self._buf.clear()
        self.command_in_flight = command
        self.expect_prompt = False

    def resync(self) -> int:
        """Drop whatever partial reply is buffered; returns the number of bytes dropped."""
        dropped = len(self._buf)
        self.garbage_bytes += dropped
        self._buf.clear()
        return dropped

    def _malformed(self, raw: bytes) -> None:
        self.malformed += 1
        self.last_malformed = raw[:80]

    def _payload_head(self) -> tuple[re.Match[bytes], int] | None:
        for head_re, groups_before_len in ((_USORD_HEAD, 1), (_USORF_HEAD, 3)):
            m = head_re.match(self._buf)
            if m:
                return m, int(m.group(groups_before_len + 1))
        return None

    def _next(self) -> Line | None:
        # A loop, not recursion: a modem may send thousands of blank or echoed lines at once.
        buf = self._buf
        while True:
            # Skip blank line endings between responses.
            while buf[:2] == b"\r\n" or buf[:1] == b"\r" or buf[:1] == b"\n":
                del buf[: 2 if buf[:2] == b"\r\n" else 1]
            if not buf:
                return None
            if self.expect_prompt and buf[:1] == WRITE_PROMPT:
                del buf[:1]
                self.expect_prompt = False
                return Line(LineKind.PROMPT, "@")
            head = self._payload_head()
            if head is not None:
                m, length = head
                if length > MAX_READ_BYTES:
                    nl = buf.find(b"\r\n", m.end())
                    if nl < 0:
                        return None  # drop the whole bad line once it has ended
                    self._malformed(bytes(buf[: nl + 2]))
                    del buf[: nl + 2]
                    continue
                end = m.end() + length
                if len(buf) < end + 1:
                    return None  # wait for the whole payload and its closing quote
                data = bytes(buf[m.end() : end])
                header = buf[: m.end() - 1].decode("ascii", "replace")
                if buf[end : end + 1] == b'"':
                    del buf[: end + 1]
                else:
                    self._malformed(bytes(buf[: end + 1]))
                    del buf[:end]
                return Line(LineKind.DATA, header, data)
            nl = buf.find(b"\r\n")
            if nl < 0:
                return None
            raw = bytes(buf[:nl])
            del buf[: nl + 2]
            text = raw.decode("ascii", "replace").strip()
            if not text:
                continue
            if text.upper() == (self.command_in_flight or "").upper():
                continue  # echo of our own command (ATE0 not yet in effect)
            kind = classify(text, self.command_in_flight)
            if kind in (LineKind.FINAL_OK, LineKind.FINAL_ERROR):
                # Nothing after the final result code belongs to the command: a +CREG: that
                # follows in the same read is a URC.
                self.command_in_flight = None
                self.expect_prompt = False
            return Line(kind, text)


# --- command builders: nothing untrusted is spliced into a command line -------------------

_SAFE_TEXT = re.compile(r"[A-Za-z0-9._\-@:/+=!#$%&*()\[\]{}~^|?,; ]{0,64}\Z")
_HOSTNAME = re.compile(r"(?=.{1,253}\Z)([A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?\.?)+\Z")
_IPV4 = re.compile(r"(\d{1,3})\.(\d{1,3})\.(\d{1,3})\.(\d{1,3})\Z")


class UnsafeParameter(GyrogateError, ValueError):
    """A value that cannot be put inside an AT command line safely."""


def quoted(value: str, what: str) -> str:
    """A string parameter in quotes; refuses quotes, control characters and non-ASCII."""
    if not _SAFE_TEXT.match(value):
        raise UnsafeParameter(f"{what} {value!r} has characters an AT command cannot carry")
    return f'"{value}"'


def check_host(host: str) -> str:
    if _IPV4.match(host):
        if all(0 <= int(p) <= 255 for p in host.split(".")):
            return host
        raise UnsafeParameter(f"host {host!r} is not a valid IPv4 address")
    if not _HOSTNAME.match(host):
        raise UnsafeParameter(f"host {host!r} is not a valid host name")
    return host


def check_port(port: int) -> int:
    if not isinstance(port, int) or not 1 <= port <= 65535:
        raise UnsafeParameter(f"port {port!r} is not in 1..65535")
    return port


def check_socket(socket_id: int) -> int:
    if not isinstance(socket_id, int) or not 0 <= socket_id <= 15:
        raise UnsafeParameter(f"socket {socket_id!r} is not in 0..15")
    return socket_id


def cmd_set_apn(apn: str, profile: int = 0) -> str:
    return f"AT+UPSD={profile},1,{quoted(apn, 'APN')}"


def cmd_set_user(user: str, profile: int = 0) -> str:
    return f"AT+UPSD={profile},2,{quoted(user, 'user name')}"


def cmd_set_password(password: str, profile: int = 0) -> str:
    return f"AT+UPSD={profile},3,{quoted(password, 'password')}"


def cmd_dns(host: str) -> str:
    return f'AT+UDNSRN=0,"{check_host(host)}"'


def cmd_socket_create(tcp: bool = True) -> str:
    return f"AT+USOCR={6 if tcp else 17}"


def cmd_socket_connect(socket_id: int, ip: str, port: int) -> str:
    if not _IPV4.match(ip):
        raise UnsafeParameter(f"connect needs an IPv4 address, got {ip!r}")
    return f'AT+USOCO={check_socket(socket_id)},"{check_host(ip)}",{check_port(port)}'


def cmd_socket_write(socket_id: int, length: int) -> str:
    if not 1 <= length <= MAX_WRITE_BYTES:
        raise UnsafeParameter(f"write length {length} is not in 1..{MAX_WRITE_BYTES}")
    return f"AT+USOWR={check_socket(socket_id)},{length}"


def cmd_socket_read(socket_id: int, length: int) -> str:
    if not 1 <= length <= MAX_READ_BYTES:
        raise UnsafeParameter(f"read length {length} is not in 1..{MAX_READ_BYTES}")
    return f"AT+USORD={check_socket(socket_id)},{length}"


def cmd_socket_close(socket_id: int) -> str:
    return f"AT+USOCL={check_socket(socket_id)}"


# --- response parsers -------------------------------------------------------------------


def _fields(text: str, prefix: str) -> list[str]:
    if not text.startswith(prefix):
        raise ValueError(f"expected {prefix!r}, got {text!r}")
    return [f.strip().strip('"') for f in text[len(prefix) :].split(",")]


@dataclass(frozen=True, slots=True)
class Registration:
    stat: int  # 0 not searching, 1 home, 2 searching, 3 denied, 4 unknown, 5 roaming
    lac: str | None = None
    ci: str | None = None

    @property
    def registered(self) -> bool:
        return self.stat in (1, 5)


def parse_creg(text: str) -> Registration:
    """+CREG: <n>,<stat>[,<lac>,<ci>] (answer) or +CREG: <stat>[,<lac>,<ci>] (URC)."""
    prefix = "+CGREG:" if text.startswith("+CGREG:") else "+CREG:"
    f = _fields(text, prefix)
    # The answer to AT+CREG? has <n> first; the URC does not. Tell them apart by arity.
    if len(f) in (2, 4):
        f = f[1:]
    stat = int(f[0])
    return Registration(stat, f[1] if len(f) > 1 else None, f[2] if len(f) > 2 else None)


def parse_csq(text: str) -> tuple[int | None, int | None]:
    """(signal dBm or None when unknown, bit error rate class or None)."""
    rssi, ber = (int(v) for v in _fields(text, "+CSQ:"))
    dbm = None if rssi == 99 else -113 + 2 * rssi
    return dbm, (None if ber == 99 else ber)


def parse_int_response(text: str, prefix: str, index: int = 0) -> int:
    return int(_fields(text, prefix)[index])


def parse_upsnd(text: str) -> tuple[int, int, str]:
    profile, param, value = _fields(text, "+UPSND:")[:3]
    return int(profile), int(param), value


def parse_dns(text: str) -> str:
    (ip,) = _fields(text, "+UDNSRN:")[:1]
    if not _IPV4.match(ip):
        raise ValueError(f"DNS answer {ip!r} is not an IPv4 address")
    return ip


def parse_usord(line: Line) -> tuple[int, bytes]:
    """(socket, payload) from a DATA line; the header's length must match the payload."""
    socket_id, length = (int(v) for v in _fields(line.text + '"', "+USORD:")[:2])
    if length != len(line.data):
        raise ValueError(f"+USORD length {length} but {len(line.data)} bytes arrived")
    return socket_id, line.data


SOCKET_ERRORS = {
    104: "connection reset by peer",
    107: "socket not connected",
    110: "connection timed out",
    111: "connection refused",
    113: "no route to host",
}


# --- further builders and parsers used by the engine, the supervisor and the sockets ------

# Command timeouts from the AT manual (docs/devices.md), by command prefix (longest prefix
# wins); the engine takes overrides from settings.
DEFAULT_TIMEOUTS_S = {
    "AT": 5.0,
    "AT+CGATT=1": 180.0,
    "AT+UPSDA": 150.0,
    "AT+USOCO": 30.0,
    "AT+UDNSRN": 70.0,
    "AT+CFUN": 180.0,
    "AT+COPS": 180.0,
}


def timeout_for(command: str, table: dict[str, float] = DEFAULT_TIMEOUTS_S) -> float:
    """The timeout (s) of `command`: the entry of the longest matching prefix."""
    best, best_len = table.get("AT", 5.0), 0
    upper = command.upper()
    for prefix, value in table.items():
        if upper.startswith(prefix.upper()) and len(prefix) > best_len:
            best, best_len = value, len(prefix)
    return best


def cmd_pdp_auth(auth: int, profile: int = 0) -> str:
    """Authentication of the PDP profile: 0 none, 1 PAP, 2 CHAP, 3 automatic."""
    if auth not in (0, 1, 2, 3):
        raise UnsafeParameter(f"auth {auth!r} is not in 0..3")
    return f"AT+UPSD={profile},6,{auth}"


def cmd_pdp_dynamic_ip(profile: int = 0) -> str:
    return f'AT+UPSD={profile},7,"0.0.0.0"'


def cmd_pdp_activate(profile: int = 0) -> str:
    return f"AT+UPSDA={profile},3"


def cmd_pdp_deactivate(profile: int = 0) -> str:
    return f"AT+UPSDA={profile},4"


def cmd_pdp_query(param: int, profile: int = 0) -> str:
    """AT+UPSND: 0 the IP address, 8 whether the profile is active."""
    if param not in (0, 1, 8):
        raise UnsafeParameter(f"UPSND parameter {param!r} is not 0, 1 or 8")
    return f"AT+UPSND={profile},{param}"


def cmd_socket_keepalive(socket_id: int, idle_ms: int) -> str:
    """TCP keep-alive of a socket: AT+USOSO=<s>,6,2,<ms> (level IPPROTO_TCP, TCP_KEEPIDLE)."""
    if not 1000 <= idle_ms <= 7_200_000:
        raise UnsafeParameter(f"keep-alive {idle_ms} ms is not in 1000..7200000")
    return f"AT+USOSO={check_socket(socket_id)},6,2,{idle_ms}"


def cmd_socket_keepalive_enable(socket_id: int) -> str:
    """SO_KEEPALIVE on: AT+USOSO=<s>,65535,8,1."""
    return f"AT+USOSO={check_socket(socket_id)},65535,8,1"


def parse_usocr(text: str) -> int:
    return check_socket(parse_int_response(text, "+USOCR:"))


def parse_usowr(text: str) -> tuple[int, int]:
    """(socket, bytes accepted) from +USOWR: <s>,<len>."""
    socket_id, length = (int(v) for v in _fields(text, "+USOWR:")[:2])
    return socket_id, length


def parse_usoer(text: str) -> int:
    return parse_int_response(text, "+USOER:")


def parse_urc_socket(text: str) -> tuple[int, int | None]:
    """(socket, length or None) of +UUSORD: <s>,<len> or +UUSOCL: <s>."""
    prefix = text.split(":", 1)[0] + ":"
    f = _fields(text, prefix)
    return int(f[0]), (int(f[1]) if len(f) > 1 and f[1] else None)


def socket_error_text(errno: int) -> str:
    return SOCKET_ERRORS.get(errno, f"socket error {errno}")
