"""UBX binary protocol of the u-blox 6 (LEA-6S): frames, configuration commands, ACKs.

Pure functions on bytes. Frames are `B5 62 class id len(LE16) payload CK_A CK_B` with an 8-bit
Fletcher checksum over class..payload (docs/devices.md). Commands are built with pyubx2; the
receiver's output mixes UBX frames (ACKs) with NMEA lines, which `MixedStreamFramer` separates.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from pyubx2 import SET, UBXMessage

from gyrogate.drivers.gps.nmea import NmeaFramer
from gyrogate.errors import GyrogateError

SYNC = b"\xb5\x62"
HEADER_BYTES = 6
CHECKSUM_BYTES = 2

CLASS_ACK = 0x05
ID_ACK_NAK = 0x00
ID_ACK_ACK = 0x01
CLASS_CFG = 0x06
ID_CFG_PRT = 0x00
ID_CFG_MSG = 0x01
ID_CFG_RATE = 0x08
ID_CFG_CFG = 0x09
CLASS_NMEA_STD = 0xF0

# Message ids of the standard NMEA sentences inside class 0xF0 (CFG-MSG targets).
NMEA_MSG_IDS: dict[str, int] = {
    "GGA": 0x00,
    "GLL": 0x01,
    "GSA": 0x02,
    "GSV": 0x03,
    "RMC": 0x04,
    "VTG": 0x05,
    "GRS": 0x06,
    "GST": 0x07,
    "ZDA": 0x08,
    "GBS": 0x09,
    "DTM": 0x0A,
}

UART1_PORT_ID = 1
# CFG-PRT mode field for 8 data bits, no parity, 1 stop bit (charLen=3, parity=4, nStopBits=0).
MODE_8N1 = 0x000008C0
PROTO_UBX = 0x01
PROTO_NMEA = 0x02
STANDARD_BAUDS = (4800, 9600, 19200, 38400, 57600, 115200, 230400)

MAX_NAV_RATE_HZ = 5.0  # u-blox 6 generation limit (docs/devices.md)


class UbxError(GyrogateError, ValueError):
    """A byte string that is not one well-formed UBX frame."""


def ubx_checksum(body: bytes) -> bytes:
    """8-bit Fletcher checksum (CK_A, CK_B) over class, id, length and payload."""
    ck_a = ck_b = 0
    for byte in body:
        ck_a = (ck_a + byte) & 0xFF
        ck_b = (ck_b + ck_a) & 0xFF
    return bytes((ck_a, ck_b))


@dataclass(frozen=True, slots=True)
class UbxFrame:
    """One checksum-verified UBX frame."""

    msg_class: int
    msg_id: int
    payload: bytes

    def to_bytes(self) -> bytes:
        return frame_bytes(self.msg_class, self.msg_id, self.payload)


def frame_bytes(msg_class: int, msg_id: int, payload: bytes = b"") -> bytes:
    """Serialize a UBX frame (sync, header, payload, checksum)."""
    body = struct.pack("<BBH", msg_class, msg_id, len(payload)) + payload
    return SYNC + body + ubx_checksum(body)


def parse_frame(data: bytes) -> UbxFrame:
    """Parse exactly one UBX frame; raises UbxError on bad sync, length or checksum."""
    if len(data) < HEADER_BYTES + CHECKSUM_BYTES or data[:2] != SYNC:
        raise UbxError(f"not a UBX frame: {data[:8].hex(' ')}")
    msg_class, msg_id, length = struct.unpack_from("<BBH", data, 2)
    if len(data) != HEADER_BYTES + length + CHECKSUM_BYTES:
        raise UbxError(f"length field {length} does not match frame of {len(data)} bytes")
    if ubx_checksum(data[2:-2]) != data[-2:]:
        raise UbxError("bad UBX checksum")
    return UbxFrame(msg_class, msg_id, bytes(data[HEADER_BYTES:-2]))


# --- configuration commands (built with pyubx2) ---


def cfg_rate(rate_hz: float, time_ref: int = 1) -> bytes:
    """CFG-RATE for a navigation rate in Hz (0 < rate_hz <= 5 on the u-blox 6).

    time_ref: 0 = UTC, 1 = GPS time (the receiver's default) for epoch alignment.
    """
    if not 0 < rate_hz <= MAX_NAV_RATE_HZ:
        raise ValueError(f"rate_hz must be in (0, {MAX_NAV_RATE_HZ}], got {rate_hz}")
    meas_rate_ms = round(1000.0 / rate_hz)
    return cfg_rate_ms(meas_rate_ms, time_ref)


def cfg_rate_ms(meas_rate_ms: int, time_ref: int = 1) -> bytes:
    """CFG-RATE with the measurement period in ms, unchecked (the receiver judges it)."""
    msg = UBXMessage("CFG", "CFG-RATE", SET, measRate=meas_rate_ms, navRate=1, timeRef=time_ref)
    return bytes(msg.serialize())


def cfg_prt_uart(baud: int, port_id: int = UART1_PORT_ID) -> bytes:
    """CFG-PRT for a UART: `baud` at 8N1, UBX and NMEA both in and out."""
    msg = UBXMessage(
        "CFG",
        "CFG-PRT",
        SET,
        portID=port_id,
        charLen=3,
        parity=4,
        nStopBits=0,
        baudRate=baud,
        inUBX=1,
        inNMEA=1,
        outUBX=1,
        outNMEA=1,
    )
    return bytes(msg.serialize())


def cfg_msg(sentence: str, rate: int) -> bytes:
    """CFG-MSG, short form (length 3: the port the command arrives on) for a standard NMEA
    sentence: output it every `rate` navigation epochs (0 disables it)."""
    msg_id = NMEA_MSG_IDS.get(sentence.upper())
    if msg_id is None:
        raise ValueError(f"unknown NMEA sentence {sentence!r}; known: {sorted(NMEA_MSG_IDS)}")
    if not 0 <= rate <= 255:
        raise ValueError(f"rate must be 0..255 epochs, got {rate}")
    payload = bytes((CLASS_NMEA_STD, msg_id, rate))
    return bytes(UBXMessage(b"\x06", b"\x01", SET, payload=payload).serialize())


def cfg_cfg_save() -> bytes:
    """CFG-CFG: save the current configuration (all sections) to battery-backed RAM and flash."""
    msg = UBXMessage(
        "CFG",
        "CFG-CFG",
        SET,
        clearMask=b"\x00\x00\x00\x00",
        saveMask=b"\x1f\x1f\x00\x00",
        loadMask=b"\x00\x00\x00\x00",
        devBBR=1,
        devFlash=1,
    )
    return bytes(msg.serialize())


# --- acknowledgements ---


@dataclass(frozen=True, slots=True)
class Ack:
    """ACK-ACK (`acked` True) or ACK-NAK for the command `msg_class`/`msg_id`."""

    acked: bool
    msg_class: int
    msg_id: int


def parse_ack(frame: UbxFrame) -> Ack | None:
    """The acknowledgement in `frame`, or None when it is not a well-formed ACK-ACK/ACK-NAK."""
    if frame.msg_class != CLASS_ACK or frame.msg_id not in (ID_ACK_ACK, ID_ACK_NAK):
        return None
    if len(frame.payload) != 2:
        return None
    return Ack(frame.msg_id == ID_ACK_ACK, frame.payload[0], frame.payload[1])


def ack_bytes(acked: bool, msg_class: int, msg_id: int) -> bytes:
    """Serialized ACK-ACK / ACK-NAK for a command (what the receiver sends)."""
    ack_id = ID_ACK_ACK if acked else ID_ACK_NAK
    return frame_bytes(CLASS_ACK, ack_id, bytes((msg_class, msg_id)))


# --- mixed NMEA/UBX stream ---


class MixedStreamFramer:
    """Splits the receiver's byte stream into NMEA lines (str) and UBX frames, in order.

    Bytes that are neither go to the NMEA framer, which counts them as garbage. A UBX header
    with an implausible length or a frame with a bad checksum is treated as garbage and the
    scan resumes one byte later, so a frame hidden behind noise is still found. At most
    `max_payload_bytes` + 8 bytes are held back while a frame is incomplete.

    max_payload_bytes: longest UBX payload accepted (bytes), default 512.
    """

    def __init__(self, nmea: NmeaFramer | None = None, max_payload_bytes: int = 512) -> None:
        self.nmea = nmea if nmea is not None else NmeaFramer()
        self.max_payload_bytes = max_payload_bytes
        self.ubx_frames = 0
        self.ubx_bad_checksum = 0
        self._held = b""

    def feed(self, data: bytes) -> list[str | UbxFrame]:
        buf = self._held + bytes(data)
        self._held = b""
        out: list[str | UbxFrame] = []
        i = 0
        n = len(buf)
        while i < n:
            j = buf.find(SYNC[:1], i)
            if j < 0:
                out.extend(self.nmea.feed(buf[i:]))
                break
            if j > i:
                out.extend(self.nmea.feed(buf[i:j]))
            if n - j < 2 or (buf[j + 1] == SYNC[1] and n - j < HEADER_BYTES):
                self._held = buf[j:]
                break
            if buf[j + 1] != SYNC[1]:
                out.extend(self.nmea.feed(buf[j : j + 1]))
                i = j + 1
                continue
            length = buf[j + 4] | (buf[j + 5] << 8)
            if length > self.max_payload_bytes:
                out.extend(self.nmea.feed(buf[j : j + 1]))
                i = j + 1
                continue
            end = j + HEADER_BYTES + length + CHECKSUM_BYTES
            if end > n:
                self._held = buf[j:]
                break
            if ubx_checksum(buf[j + 2 : end - 2]) != buf[end - 2 : end]:
                self.ubx_bad_checksum += 1
                out.extend(self.nmea.feed(buf[j : j + 1]))
                i = j + 1
                continue
            # A receiver never splits a message, so a partial NMEA line before a frame is lost.
            self.nmea.interrupt()
            out.append(UbxFrame(buf[j + 2], buf[j + 3], bytes(buf[j + HEADER_BYTES : end - 2])))
            self.ubx_frames += 1
            i = end
        return out
