"""The u-blox LEA-6S over a UART: fixes out, UBX configuration in.

`GpsReceiver` wraps an open `serial.Serial` (on the car `/dev/ttyAMA0`; in tests the slave side
of the GPS emulator's pseudo-terminal). Bytes go through `MixedStreamFramer` (NMEA lines and
UBX frames), `NmeaDecoder` (typed deltas, bad input counted and dropped) and `EpochAssembler`
(one `GpsFix` per navigation epoch). A receiver in binary mode (NMEA off, UBX-NAV on, as gpsd
leaves it) gives its fixes through `NavEpochAssembler`; with both on, each epoch's fix comes
once (the first to complete). `sky` keeps the satellites and DOPs of the NMEA GSV/GSA.

Reading, blocking: `read_fix()`, `read_fixes()`, `poll()`. Reading from asyncio: `fixes()`, an
async iterator driven by `loop.add_reader` on the port's file descriptor, so a daemon task
awaits fixes without a thread; the callback only reads what the kernel already holds. The
object is not thread-safe: use it from one thread (or one event loop) at a time, and run the
blocking configuration calls before starting `fixes()` (or from the same loop via
`asyncio.to_thread` while no `fixes()` iterator is active).

Timeouts are wall-clock seconds (this is the driver for the real device).
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from collections.abc import AsyncGenerator, Iterator
from dataclasses import dataclass
from typing import Any

import serial

from gyrogate.drivers.gps import ubx
from gyrogate.drivers.gps.epoch import EpochAssembler
from gyrogate.drivers.gps.nmea import DEFAULT_MAX_LINE_BYTES, NmeaDecoder, NmeaFramer
from gyrogate.drivers.gps.sky import GpsSky, SkyTracker
from gyrogate.drivers.gps.ubx_nav import CLASS_NAV, NavEpochAssembler
from gyrogate.errors import GyrogateError
from gyrogate.log import get_logger
from gyrogate.records import GpsFix

log = get_logger(__name__)

DEFAULT_SENTENCES = frozenset({"RMC", "VTG", "GGA", "GSA", "GSV", "GLL"})
SAME_EPOCH_S = 0.005  # NMEA times have 10 ms resolution
_COMMAND_NAMES = {
    (ubx.CLASS_CFG, ubx.ID_CFG_PRT): "CFG-PRT",
    (ubx.CLASS_CFG, ubx.ID_CFG_MSG): "CFG-MSG",
    (ubx.CLASS_CFG, ubx.ID_CFG_RATE): "CFG-RATE",
    (ubx.CLASS_CFG, ubx.ID_CFG_CFG): "CFG-CFG",
}


class GpsConfigError(GyrogateError, RuntimeError):
    """A UBX configuration command was rejected (`nak` True: ACK-NAK) or not answered in time."""

    def __init__(self, message: str, *, nak: bool = False) -> None:
        super().__init__(message)
        self.nak = nak


class GpsTimeoutError(GyrogateError, TimeoutError):
    """No fix arrived within the timeout (the receiver is silent or sends only noise)."""


@dataclass(frozen=True, slots=True)
class GpsStats:
    """Counters since the receiver object was created (a snapshot)."""

    bytes_read: int
    sentences: int  # valid, decoded NMEA sentences
    fixes: int
    valid_fixes: int
    bad_checksums: int
    truncated: int
    overlong: int
    unknown: int
    nonsense: int
    garbage_bytes: int
    ubx_frames: int
    ubx_bad_checksums: int
    acks: int
    naks: int
    unsolicited_acks: int  # ACK/NAK frames for no command being waited on (dropped)
    nav_malformed: int  # UBX-NAV frames of the wrong length (dropped)
    last_fix_t_unix_s: float  # receiver UTC of the last fix; NaN before the first
    last_fix_monotonic_s: float  # time.monotonic() when it arrived; NaN before the first


class GpsReceiver:
    """A u-blox 6 receiver on an open serial port.

    port: an open `serial.Serial` at the receiver's current baud. Its read timeout is set to
        `poll_s` (unless already shorter) so that the receiver can keep its own deadlines.
    fix_timeout_s: default wait for a fix before GpsTimeoutError (s), default 3.0 (three epochs
        at the receiver's 1 Hz default).
    ack_timeout_s: wait for the ACK of each UBX command before GpsConfigError (s), default 1.0.
    quiet_flush_s: an epoch still waiting for a sentence is emitted after the line has been
        quiet this long (s), default 0.25 (shorter than the gap between 1-5 Hz epochs, longer
        than one sentence at 4800 baud).
    poll_s: longest single blocking read (s), default 0.05.
    max_line_bytes: longest NMEA line accepted (bytes), default 128.
    """

    def __init__(
        self,
        port: serial.Serial,
        *,
        fix_timeout_s: float = 3.0,
        ack_timeout_s: float = 1.0,
        quiet_flush_s: float = 0.25,
        poll_s: float = 0.05,
        max_line_bytes: int = DEFAULT_MAX_LINE_BYTES,
    ) -> None:
        self.port = port
        self.fix_timeout_s = fix_timeout_s
        self.ack_timeout_s = ack_timeout_s
        self.quiet_flush_s = quiet_flush_s
        if not port.timeout or port.timeout > poll_s:  # None blocks forever, 0 would spin
            port.timeout = poll_s
        self._decoder = NmeaDecoder(max_line_bytes)
        self._framer = ubx.MixedStreamFramer(NmeaFramer(max_line_bytes, self._decoder.stats))
        self._epochs = EpochAssembler()
        self._sky = SkyTracker()
        self._nav = NavEpochAssembler()
        self._rates = dict.fromkeys(DEFAULT_SENTENCES, 1)
        self._pending: collections.deque[GpsFix] = collections.deque()
        # Only acknowledgements of the command being waited on are kept (at most a handful
        # per command): a receiver that ACKs on its own must not grow memory.
        self._acks: collections.deque[ubx.Ack] = collections.deque(maxlen=8)
        self._awaiting: tuple[int, int] | None = None
        self._n_unsolicited_acks = 0
        self._bytes_read = 0
        self._fixes = 0
        self._valid_fixes = 0
        self._n_acks = 0
        self._n_naks = 0
        self._last_fix: GpsFix | None = None
        self._last_fix_mono_s = math.nan
        self._last_byte_mono_s = time.monotonic()
        self._logged: set[str] = set()
        self.rate_hz = 1.0

    @classmethod
    def open(cls, path: str, baud: int = 9600, **kwargs: Any) -> GpsReceiver:
        """Open the serial device `path` at `baud` (8N1) and wrap it; kwargs as for the class."""
        return cls(serial.Serial(path, baudrate=baud, timeout=kwargs.get("poll_s", 0.05)), **kwargs)

    def close(self) -> None:
        self.port.close()

    def __enter__(self) -> GpsReceiver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def name(self) -> str:
        return str(getattr(self.port, "port", None) or "serial")

    # --- byte intake (pure processing; no I/O) ---

    def feed(self, data: bytes) -> list[GpsFix]:
        """Process bytes read from the receiver; returns (and queues for readers) the fixes
        they complete. UBX acknowledgements are kept for `command`."""
        if not data:
            return []
        self._bytes_read += len(data)
        self._last_byte_mono_s = time.monotonic()
        new: list[GpsFix] = []
        for item in self._framer.feed(data):
            if isinstance(item, str):
                delta = self._decoder.decode_line(item)
                if delta is not None:
                    self._sky.push(delta)
                    new.extend(self._epochs.push(delta))
            else:
                if item.msg_class == CLASS_NAV:
                    self._nav.geoid_sep_m = _known(self._sky.sky.geoid_sep_m, self._nav.geoid_sep_m)
                    new.extend(self._nav.push(item))
                    continue
                ack = ubx.parse_ack(item)
                if ack is None:
                    continue
                if (ack.msg_class, ack.msg_id) == self._awaiting:
                    self._acks.append(ack)
                else:
                    self._unsolicited(ack)
        self._note_problems()
        for fix in new:
            self._accept(fix)
        return new

    def _unsolicited(self, ack: ubx.Ack) -> None:
        self._n_unsolicited_acks += 1
        if "unsolicited_ack" not in self._logged:
            self._logged.add("unsolicited_ack")
            log.warning(
                "gps_unsolicited_ack",
                port=self.name,
                acked=ack.acked,
                msg_class=f"0x{ack.msg_class:02X}",
                msg_id=f"0x{ack.msg_id:02X}",
                note="counted in stats.unsolicited_acks; logged once",
            )

    def _accept(self, fix: GpsFix) -> None:
        last = self._last_fix
        if last is not None and abs(fix.t_unix_s - last.t_unix_s) < SAME_EPOCH_S:
            # NMEA and UBX-NAV both on: the epoch's second fix is the same fix.
            return
        self._fixes += 1
        self._valid_fixes += fix.valid
        self._last_fix = fix
        self._last_fix_mono_s = time.monotonic()
        self._pending.append(fix)

    def _flush_if_quiet(self) -> None:
        if time.monotonic() - self._last_byte_mono_s >= self.quiet_flush_s:
            for fix in (self._epochs.flush(), self._nav.flush()):
                if fix is not None:
                    self._accept(fix)

    def _note_problems(self) -> None:
        stats = self._decoder.stats
        for kind, count in (
            ("bad_checksum", stats.bad_checksum),
            ("truncated", stats.truncated),
            ("overlong", stats.overlong),
            ("unknown", stats.unknown),
            ("nonsense", stats.nonsense),
            ("garbage", stats.garbage_bytes),
            ("ubx_bad_checksum", self._framer.ubx_bad_checksum),
            ("ubx_nav_malformed", self._nav.malformed),
        ):
            if count and kind not in self._logged:
                self._logged.add(kind)
                last = self._decoder.last_error
                log.warning(
                    "gps_bad_input",
                    port=self.name,
                    kind=kind,
                    example=str(last) if last is not None else None,
                    note="counted in stats; logged once per kind",
                )

    def _read_available(self) -> int:
        """Read whatever the port holds, blocking at most the port's timeout for the first byte."""
        waiting = self.port.in_waiting
        data = self.port.read(waiting if waiting else 1)
        if data and not waiting:
            more = self.port.in_waiting
            if more:
                data += self.port.read(more)
        self.feed(data)
        return len(data)

    # --- blocking reads ---

    def read_fix(self, timeout_s: float | None = None) -> GpsFix:
        """The next fix (valid or not); GpsTimeoutError when none comes within `timeout_s`
        (default `fix_timeout_s`)."""
        deadline = time.monotonic() + (self.fix_timeout_s if timeout_s is None else timeout_s)
        while not self._pending:
            if time.monotonic() >= deadline:
                raise GpsTimeoutError(
                    f"no GPS fix on {self.name} within "
                    f"{self.fix_timeout_s if timeout_s is None else timeout_s:g} s "
                    f"({self._bytes_read} bytes read so far)"
                )
            if not self._read_available():
                self._flush_if_quiet()
        return self._pending.popleft()

    def read_fixes(
        self, count: int | None = None, timeout_s: float | None = None
    ) -> Iterator[GpsFix]:
        """Fixes as they come: `count` of them (None = forever); each waits at most
        `timeout_s` (default `fix_timeout_s`) and raises GpsTimeoutError after that."""
        n = 0
        while count is None or n < count:
            yield self.read_fix(timeout_s)
            n += 1

    def __iter__(self) -> Iterator[GpsFix]:
        return self.read_fixes()

    def poll(self, duration_s: float = 0.0) -> list[GpsFix]:
        """All fixes that arrive within `duration_s` (plus any already queued); never raises
        a timeout."""
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            if not self._read_available():
                self._flush_if_quiet()
        if self.port.in_waiting:
            self._read_available()
        self._flush_if_quiet()
        out = list(self._pending)
        self._pending.clear()
        return out

    # --- asyncio ---

    async def fixes(self, timeout_s: float | None = None) -> AsyncGenerator[GpsFix, None]:
        """Async iterator of fixes for a daemon task; raises GpsTimeoutError when no fix comes
        within `timeout_s` (default `fix_timeout_s`). Reads happen in a `loop.add_reader`
        callback on the port's file descriptor, so nothing blocks the loop."""
        limit_s = self.fix_timeout_s if timeout_s is None else timeout_s
        loop = asyncio.get_running_loop()
        ready = asyncio.Event()
        failure: list[BaseException] = []
        fd = self.port.fileno()

        def on_readable() -> None:
            try:
                waiting = self.port.in_waiting
                self.feed(self.port.read(waiting if waiting else 1))
            except (OSError, serial.SerialException) as exc:
                failure.append(exc)
                loop.remove_reader(fd)
            if self._pending or failure:
                ready.set()

        loop.add_reader(fd, on_readable)
        try:
            last_fix_s = time.monotonic()
            while True:
                while self._pending:
                    last_fix_s = time.monotonic()
                    yield self._pending.popleft()
                if failure:
                    raise failure[0]
                ready.clear()
                remaining = last_fix_s + limit_s - time.monotonic()
                if remaining <= 0:
                    raise GpsTimeoutError(f"no GPS fix on {self.name} within {limit_s:g} s")
                try:
                    # asyncio.timeout, not wait_for: Python 3.11's wait_for can swallow the
                    # cancellation that stops this loop when the event is set at that moment.
                    async with asyncio.timeout(min(remaining, self.quiet_flush_s)):
                        await ready.wait()
                except TimeoutError:
                    self._flush_if_quiet()
        finally:
            loop.remove_reader(fd)

    # --- UBX configuration ---

    def command(self, frame: bytes, timeout_s: float | None = None) -> None:
        """Send one UBX CFG command and wait for its ACK-ACK (default `ack_timeout_s`).

        Raises GpsConfigError on ACK-NAK or when no acknowledgement comes in time. Fixes that
        arrive meanwhile are kept for the readers.
        """
        request = ubx.parse_frame(frame)
        what = _COMMAND_NAMES.get(
            (request.msg_class, request.msg_id),
            f"UBX 0x{request.msg_class:02X} 0x{request.msg_id:02X}",
        )
        limit_s = self.ack_timeout_s if timeout_s is None else timeout_s
        self._acks.clear()
        self._awaiting = (request.msg_class, request.msg_id)
        try:
            self._await_ack(frame, request, what, limit_s)
        finally:
            self._awaiting = None
            self._acks.clear()

    def _await_ack(self, frame: bytes, request: ubx.UbxFrame, what: str, limit_s: float) -> None:
        self.port.write(frame)
        self.port.flush()
        deadline = time.monotonic() + limit_s
        while True:
            while self._acks:
                ack = self._acks.popleft()
                if ack.acked:
                    self._n_acks += 1
                    log.info("gps_configured", port=self.name, command=what)
                    return
                self._n_naks += 1
                raise GpsConfigError(
                    f"GPS on {self.name} rejected {what} (ACK-NAK), payload "
                    f"{request.payload.hex(' ') or 'empty'}",
                    nak=True,
                )
            if time.monotonic() >= deadline:
                raise GpsConfigError(
                    f"GPS on {self.name} did not acknowledge {what} within {limit_s:g} s "
                    f"(at {self.port.baudrate} baud; is the receiver connected and at this baud?)"
                )
            self._read_available()

    def configure_rate(self, rate_hz: float) -> None:
        """Navigation (and NMEA output) rate, 0 < rate_hz <= 5 (the u-blox 6 limit).

        At 9600 baud the default six sentences need about 0.5 s per epoch: above ~2 Hz also
        raise the baud (`set_baud`) or disable sentences (`set_message_rate`).
        """
        self.command(ubx.cfg_rate(rate_hz))
        self.rate_hz = rate_hz

    def set_baud(self, baud: int) -> None:
        """Change the receiver's UART speed (CFG-PRT, 8N1, UBX+NMEA) and follow it.

        The receiver acknowledges at the old speed, then switches. If the ACK is lost, a valid
        NMEA sentence heard at the new speed also counts as success; otherwise the port goes
        back to the old speed and GpsConfigError is raised.
        """
        if baud not in ubx.STANDARD_BAUDS:
            raise ValueError(f"baud must be one of {ubx.STANDARD_BAUDS}, got {baud}")
        old = self.port.baudrate
        try:
            self.command(ubx.cfg_prt_uart(baud))
        except GpsConfigError as exc:
            if exc.nak or not self._hears_nmea_at(baud):
                self.port.baudrate = old
                raise
            log.warning("gps_baud_without_ack", port=self.name, baud=baud)
            return
        self.listen_at(baud)

    def listen_at(self, baud: int) -> None:
        """Read the port at `baud` from now on (the receiver's own speed is not changed: see
        set_baud); a sentence begun at the old speed is dropped, not mixed into the next."""
        self.port.baudrate = baud
        self._framer.nmea.interrupt()

    def _hears_nmea_at(self, baud: int) -> bool:
        self.listen_at(baud)
        before = self._decoder.stats.sentences
        deadline = time.monotonic() + self.ack_timeout_s
        while time.monotonic() < deadline:
            self._read_available()
            if self._decoder.stats.sentences > before:
                return True
        return False

    def set_message_rate(self, sentence: str, rate: int) -> None:
        """Output NMEA `sentence` ('GGA', 'RMC', ...) every `rate` epochs; 0 disables it.

        The epoch merger then waits for the sentences still sent every epoch: RMC and GGA, or
        GSA in place of a disabled GGA (it carries HDOP and the satellites used).
        """
        self.command(ubx.cfg_msg(sentence, rate))
        self._rates[sentence.upper()] = rate
        every_epoch = {kind for kind, n in self._rates.items() if n == 1}
        required = every_epoch & {"RMC", "GGA"}
        if "GGA" not in every_epoch:
            required |= every_epoch & {"GSA"}
        self._epochs.required = frozenset(required or every_epoch & {"GLL", "VTG"})

    def save_config(self) -> None:
        """Save the current configuration to battery-backed RAM and flash (CFG-CFG)."""
        self.command(ubx.cfg_cfg_save())

    @property
    def sky(self) -> GpsSky:
        """The satellites in view (GSV), those used and the DOPs (GSA), the geoid separation
        (GGA), as of the latest sentences."""
        return self._sky.sky

    # --- statistics ---

    @property
    def stats(self) -> GpsStats:
        s = self._decoder.stats
        last = self._last_fix
        return GpsStats(
            bytes_read=self._bytes_read,
            sentences=s.sentences,
            fixes=self._fixes,
            valid_fixes=self._valid_fixes,
            bad_checksums=s.bad_checksum,
            truncated=s.truncated,
            overlong=s.overlong,
            unknown=s.unknown,
            nonsense=s.nonsense,
            garbage_bytes=s.garbage_bytes,
            ubx_frames=self._framer.ubx_frames,
            ubx_bad_checksums=self._framer.ubx_bad_checksum,
            acks=self._n_acks,
            naks=self._n_naks,
            unsolicited_acks=self._n_unsolicited_acks,
            nav_malformed=self._nav.malformed,
            last_fix_t_unix_s=last.t_unix_s if last is not None else math.nan,
            last_fix_monotonic_s=self._last_fix_mono_s,
        )


def _known(value: float, fallback: float) -> float:
    return value if math.isfinite(value) else fallback
