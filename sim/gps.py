"""A u-blox LEA-6S on a pseudo-terminal: NMEA and UBX out, UBX configuration in.

`GpsEmulator` owns the master side of a real pty; the driver opens the slave path (`.port`)
with pyserial exactly as it opens `/dev/ttyAMA0` on the car. A background thread writes, per
navigation epoch of the clock, the receiver's output for the source's fix: the UBX-NAV
messages that are switched on (none at power-up), then the NMEA sentences that are on (RMC VTG
GGA GSA GSV.. GLL at power-up, after the $GPTXT banner). Another thread reads UBX commands and
answers them as the u-blox 6 does (`gyrogate.sim.gps_ubx`: CFG-MSG, CFG-PRT, CFG-RATE,
CFG-NAV5, CFG-SBAS, CFG-CFG, MON-VER; ACK-ACK, ACK-NAK), so gpsd can identify the receiver,
switch it to binary output and get fixes, and the gateway's own driver can configure it.

Timing model (all in the clock's simulated seconds):
- The UART sends 10 bits per byte at the emulated baud. A sentence is written to the pty when
  its last byte would have left the receiver, so at 9600 baud a full 1 Hz epoch (~500 bytes)
  spreads over ~0.53 s.
- Output goes through a transmit buffer of `tx_buffer_bytes` (default 4096; the u-blox 6 buffer
  size is not confirmed against the vendor document, so it is a parameter). When the epoch's
  sentences do not fit, whole sentences are dropped, as the receiver does: at 5 Hz and 9600
  baud the default six sentences (~2.5 kB/s) exceed the line (960 B/s), so output first falls
  behind (latency grows to ~4 s) and then sentences are dropped (`stats.sentences_dropped`).
- UBX-NAV messages are queued and dropped like sentences. Answers to commands join the same
  buffer (never dropped) and so wait behind queued output. CFG-PRT is acknowledged at the old
  baud; the new baud applies from the next byte after the ACK.
- When the slave's configured speed (termios on the pty, which Linux shares between master and
  slave) differs from the emulated baud, the reader gets random bytes instead of the
  sentences, as from a real UART at the wrong speed, and commands it sends are not understood.

Faults, scripted by time (`faults=[GpsFault(t_s, kind, ...)]`) or called while running:
garbage bytes, truncated lines, bad checksums, silence (nothing written, commands ignored)
and no-fix periods.

Emulator simplifications: only the six default NMEA sentences can be switched on (CFG-MSG
for GST, ZDA, GBS and the others is ACKed when it switches them off, their power-up state,
and NAKed otherwise); NMEA input ($PUBX) is ignored; a UBX frame with a bad checksum is
ignored (a receiver cannot tell whom to NAK); CFG-CFG is acknowledged without storing
anything.
"""

from __future__ import annotations

import argparse
import collections
import math
import os
import random
import struct
import termios
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

from gyrogate.drivers.gps import ubx
from gyrogate.log import get_logger
from gyrogate.sim.clock import Clock, RealClock, ScaledClock
from gyrogate.sim.gps_sentences import (
    BANNER,
    SENTENCE_ORDER,
    epoch_bodies,
    sentence_bytes,
    sky,
)
from gyrogate.sim.gps_ubx import NavInput, Ublox6Config, nav_frames
from gyrogate.sim.pty_device import PtyDevice
from gyrogate.sim.source import GpsSource, ParkedGps

log = get_logger(__name__)

BITS_PER_BYTE = 10  # start + 8 data + stop (8N1)
DEFAULT_TX_BUFFER_BYTES = 4096
# Sentences the u-blox 6 has but the emulator does not write: CFG-MSG may switch them off.
_OFF_ONLY_SENTENCES = ("GST", "ZDA", "GBS", "GRS", "DTM")

FaultKind = Literal["garbage", "truncate", "bad_checksum", "silence", "no_fix"]


@dataclass(frozen=True, slots=True, order=True)
class GpsFault:
    """One scripted fault at simulated time `t_s` (s).

    kind: "garbage" (`n_bytes` random bytes on the line), "truncate" (the next `count`
    sentences lose their tail and line end), "bad_checksum" (the next `count` sentences carry
    a corrupted character), "silence" (nothing written and commands ignored for
    `duration_s`), "no_fix" (the receiver reports no fix for `duration_s`; `keep_time` False
    gives the cold-start forms without time).
    """

    t_s: float
    kind: FaultKind = field(compare=False)
    duration_s: float = field(default=0.0, compare=False)
    count: int = field(default=1, compare=False)
    n_bytes: int = field(default=32, compare=False)
    keep_time: bool = field(default=True, compare=False)


@dataclass(slots=True)
class GpsEmulatorStats:
    epochs: int = 0
    epochs_silenced: int = 0
    sentences_queued: int = 0
    sentences_written: int = 0
    sentences_dropped: int = 0  # transmit buffer full
    nav_messages_written: int = 0  # UBX-NAV frames
    nav_messages_dropped: int = 0  # transmit buffer full
    bytes_written: int = 0
    bytes_scrambled: int = 0  # written while the reader's baud did not match
    bytes_lost_no_reader: int = 0  # the pty buffer was full (nobody reading)
    garbage_bytes_injected: int = 0
    truncated_written: int = 0
    bad_checksums_written: int = 0
    ubx_received: int = 0
    ubx_bad_checksum: int = 0
    input_bytes_ignored: int = 0
    acks: int = 0
    naks: int = 0
    polls_answered: int = 0
    ubx_ignored: int = 0  # frames of classes the receiver does not answer


@dataclass(slots=True)
class _TxItem:
    data: bytes
    ready_s: float  # when it entered the transmit buffer (simulated s)
    counts_as_sentence: bool = True
    after: Callable[[], None] | None = None
    is_nav: bool = False


class GpsEmulator(PtyDevice):
    """A u-blox LEA-6S on the master side of a pseudo-terminal.

    source: the world's GPS solution (default `ParkedGps()`: parked in Sofia with a fix).
    clock: simulated time (default `RealClock()`); epochs fall on multiples of the period.
    rate_hz: initial navigation rate (Hz), default 1, at most 5.
    baud: initial UART speed (baud), default 9600.
    faults: scripted faults (see `GpsFault`).
    tx_buffer_bytes: the receiver's transmit buffer (bytes), default 4096.
    banner: write the $GPTXT start-up banner, default True.
    seed: for the random bytes of garbage and of a mismatched baud.

    Use as a context manager (or `start()`/`close()`); `.port` is the slave device path.
    """

    def __init__(
        self,
        source: GpsSource | None = None,
        clock: Clock | None = None,
        *,
        rate_hz: float = 1.0,
        baud: int = 9600,
        faults: Sequence[GpsFault] = (),
        tx_buffer_bytes: int = DEFAULT_TX_BUFFER_BYTES,
        banner: bool = True,
        seed: int = 0,
    ) -> None:
        if not 0 < rate_hz <= ubx.MAX_NAV_RATE_HZ:
            raise ValueError(f"rate_hz must be in (0, {ubx.MAX_NAV_RATE_HZ}], got {rate_hz}")
        if baud not in ubx.STANDARD_BAUDS:
            raise ValueError(f"baud must be one of {ubx.STANDARD_BAUDS}, got {baud}")
        self.source: GpsSource = source if source is not None else ParkedGps()
        self.clock: Clock = clock if clock is not None else RealClock()
        self.tx_buffer_bytes = tx_buffer_bytes
        self.banner = banner
        self.stats = GpsEmulatorStats()
        self._period_s = round(1000.0 / rate_hz) / 1000.0
        self._baud = baud
        self._cfg = Ublox6Config(
            SENTENCE_ORDER,
            SENTENCE_ORDER,
            _OFF_ONLY_SENTENCES,
            baud=baud,
            meas_rate_ms=round(self._period_s * 1000.0),
        )
        self._last_alt: tuple[float, float] | None = None  # (t_s, alt_m) of the last fix
        self._start_s: float | None = None
        self._script = collections.deque(sorted(faults))
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._queue: collections.deque[_TxItem] = collections.deque()
        self._queued_bytes = 0
        self._pending_truncate = 0
        self._pending_bad_checksum = 0
        self._silence_until_s = -math.inf
        self._no_fix_until_s = -math.inf
        self._no_fix_keep_time = True
        self._period_changed = False
        self._wake = threading.Event()
        super().__init__()
        self._set_slave_speed(baud)
        os.set_blocking(self._master, False)

    # --- life cycle ---

    def _thread_targets(self) -> Sequence[tuple[Callable[[], None], str]]:
        return ((self._run_tx, "gyrogate-gps-emu-tx"), (self._run_rx, "gyrogate-gps-emu-rx"))

    def _wake_threads(self) -> None:
        self._wake.set()

    # --- state ---

    @property
    def rate_hz(self) -> float:
        return 1.0 / self._period_s

    @property
    def baud(self) -> int:
        return self._baud

    @property
    def message_rates(self) -> dict[str, int]:
        """Output rate (every n epochs, 0 = off) per NMEA sentence type the receiver writes."""
        with self._lock:
            rates = self._cfg.nmea_rates()
        return {kind: rates[kind] for kind in SENTENCE_ORDER}

    @property
    def nav_rates(self) -> dict[str, int]:
        """Output rate (every n epochs, 0 = off) per UBX-NAV message ("SOL", "SVINFO", ...)."""
        with self._lock:
            return self._cfg.nav_rates()

    @property
    def protocols_out(self) -> frozenset[str]:
        """What UART1 outputs ("UBX", "NMEA"), after CFG-PRT."""
        with self._lock:
            on = {"UBX": self._cfg.ubx_out, "NMEA": self._cfg.nmea_out}
        return frozenset(name for name, yes in on.items() if yes)

    # --- faults (callable from any thread) ---

    def inject_garbage(self, n_bytes: int = 32) -> None:
        """Put `n_bytes` random bytes on the line now (between sentences)."""
        noise = bytes(self._rng.randrange(256) for _ in range(n_bytes))
        with self._lock:
            self.stats.garbage_bytes_injected += n_bytes
            self._queue.append(_TxItem(noise, self.clock.now_s(), counts_as_sentence=False))
        self._wake.set()

    def truncate_next(self, count: int = 1) -> None:
        """The next `count` sentences lose their tail, checksum and line end."""
        with self._lock:
            self._pending_truncate += count

    def corrupt_checksum_next(self, count: int = 1) -> None:
        """The next `count` sentences carry one wrong character (checksum no longer matches)."""
        with self._lock:
            self._pending_bad_checksum += count

    def silence(self, duration_s: float) -> None:
        """Write nothing and ignore commands for `duration_s` of simulated time."""
        with self._lock:
            self._silence_until_s = self.clock.now_s() + duration_s
            self._queue.clear()
            self._queued_bytes = 0

    def no_fix(self, duration_s: float, keep_time: bool = True) -> None:
        """Report no fix for `duration_s` (keep_time False: without time, as at cold start)."""
        with self._lock:
            self._no_fix_until_s = self.clock.now_s() + duration_s
            self._no_fix_keep_time = keep_time

    def _apply_script(self, now_s: float) -> None:
        while self._script and self._script[0].t_s <= now_s:
            fault = self._script.popleft()
            log.debug("gps_emulator_fault", kind=fault.kind, t_s=fault.t_s)
            if fault.kind == "garbage":
                self.inject_garbage(fault.n_bytes)
            elif fault.kind == "truncate":
                self.truncate_next(fault.count)
            elif fault.kind == "bad_checksum":
                self.corrupt_checksum_next(fault.count)
            elif fault.kind == "silence":
                self.silence(fault.duration_s)
            elif fault.kind == "no_fix":
                self.no_fix(fault.duration_s, fault.keep_time)
            else:
                raise ValueError(f"unknown GPS fault kind {fault.kind!r}")

    # --- transmit side ---

    def _run_tx(self) -> None:
        try:
            self._tx_loop()
        except OSError as exc:
            if not self._stop.is_set():
                log.error("gps_emulator_tx_failed", error=str(exc))

    def _tx_loop(self) -> None:
        now = self.clock.now_s()
        self._start_s = now
        if self.banner:
            with self._lock:
                for body in BANNER:
                    self._enqueue_sentence(sentence_bytes(body), now)
        next_epoch_s = math.ceil(now / self._period_s - 1e-9) * self._period_s
        line_free_s = now
        epoch_index = 0
        while not self._stop.is_set():
            now = self.clock.now_s()
            self._apply_script(now)
            if self._period_changed:
                self._period_changed = False
                next_epoch_s = (math.floor(now / self._period_s + 1e-9) + 1) * self._period_s
            with self._lock:
                head = self._queue[0] if self._queue else None
                byte_s = BITS_PER_BYTE / self._baud
            if head is not None:
                done_s = max(line_free_s, head.ready_s) + len(head.data) * byte_s
                if done_s <= next_epoch_s:
                    if self._wait_until(done_s):
                        self._transmit_head(head)
                        line_free_s = done_s
                    continue
            if not self._wait_until(next_epoch_s):
                continue
            self._epoch(next_epoch_s, epoch_index)
            epoch_index += 1
            next_epoch_s += self._period_s

    def _epoch(self, t_s: float, index: int) -> None:
        self._apply_script(t_s)
        with self._lock:
            if t_s < self._silence_until_s:
                self.stats.epochs_silenced += 1
                return
            no_fix = t_s < self._no_fix_until_s
            keep_time = self._no_fix_keep_time
            enabled: set[str] = set()
            nav: list[str] = []
            if self._cfg.nmea_out:
                rates = self._cfg.nmea_rates()
                enabled = {k for k in SENTENCE_ORDER if rates[k] and index % rates[k] == 0}
            if self._cfg.ubx_out:
                nav = [k for k, n in self._cfg.nav_rates().items() if n and index % n == 0]
        fix = self.source.fix(t_s)
        if no_fix:
            fix = replace(
                fix,
                lat_deg=math.nan,
                lon_deg=math.nan,
                alt_m=math.nan,
                speed_mps=math.nan,
                course_deg=math.nan,
                valid=False,
                hdop=math.nan,
                num_sats=0,
            )
        sats = sky(fix.num_sats if fix.valid else 0, t_s)
        has_time = keep_time or not no_fix
        bodies = epoch_bodies(fix, sats, keep_time=has_time, enabled=frozenset(enabled))
        frames = nav_frames(
            NavInput(
                fix,
                sats,
                climb_mps=self._climb_mps(t_s, fix.alt_m if fix.valid else math.nan),
                has_time=has_time,
                msss=round((t_s - (self._start_s or 0.0)) * 1000.0),
            ),
            nav,
        )
        with self._lock:
            self.stats.epochs += 1
            for frame in frames:
                if self._queued_bytes + len(frame) > self.tx_buffer_bytes:
                    self.stats.nav_messages_dropped += 1
                    continue
                self._queue.append(_TxItem(frame, t_s, is_nav=True))
                self._queued_bytes += len(frame)
            for body in bodies:
                self._enqueue_sentence(self._apply_line_faults(sentence_bytes(body)), t_s)
        self._wake.set()

    def _climb_mps(self, t_s: float, alt_m: float) -> float:
        """Vertical speed from the altitude of the previous fix (0 without one)."""
        last, self._last_alt = self._last_alt, (t_s, alt_m) if math.isfinite(alt_m) else None
        if last is None or not math.isfinite(alt_m) or t_s <= last[0]:
            return 0.0
        return (alt_m - last[1]) / (t_s - last[0])

    def _apply_line_faults(self, line: bytes) -> bytes:
        if self._pending_bad_checksum:
            self._pending_bad_checksum -= 1
            self.stats.bad_checksums_written += 1
            star = line.rindex(b"*")
            digits = [i for i in range(1, star) if 0x30 <= line[i] <= 0x39]
            if digits:
                i = self._rng.choice(digits)
                wrong = 0x30 + (line[i] - 0x30 + 1 + self._rng.randrange(9)) % 10
                line = line[:i] + bytes((wrong,)) + line[i + 1 :]
            else:
                wrong_cs = int(line[star + 1 : star + 3], 16) ^ 0x01
                line = line[: star + 1] + b"%02X" % wrong_cs + line[star + 3 :]
        if self._pending_truncate:
            self._pending_truncate -= 1
            self.stats.truncated_written += 1
            line = line[: self._rng.randrange(1, max(2, len(line) - 4))]
        return line

    def _enqueue_sentence(self, line: bytes, t_s: float) -> None:
        """Into the transmit buffer, or dropped when it does not fit (lock held)."""
        if self._queued_bytes + len(line) > self.tx_buffer_bytes:
            self.stats.sentences_dropped += 1
            return
        self._queue.append(_TxItem(line, t_s))
        self._queued_bytes += len(line)
        self.stats.sentences_queued += 1

    def _transmit_head(self, item: _TxItem) -> None:
        with self._lock:
            if not self._queue or self._queue[0] is not item:
                return  # the queue was cleared (silence) while waiting
            self._queue.popleft()
            if item.counts_as_sentence:
                self._queued_bytes -= len(item.data)
            silent = self.clock.now_s() < self._silence_until_s
        # Judged before `after` runs: the ACK of a baud change leaves at the old speed, and
        # the new one is in effect by the time the reader has the ACK.
        scramble = not self._reader_speed_matches()
        if item.after is not None:
            item.after()
        if not silent:
            self._write(item.data, scramble)
            if item.is_nav:
                self.stats.nav_messages_written += 1
            elif item.counts_as_sentence:
                self.stats.sentences_written += 1

    def _write(self, data: bytes, scramble: bool) -> None:
        if scramble:
            self.stats.bytes_scrambled += len(data)
            data = bytes(self._rng.randrange(256) for _ in range(len(data)))
        written = self._write_master(data, wait=False)
        self.stats.bytes_written += written
        self.stats.bytes_lost_no_reader += len(data) - written

    def _wait_until(self, t_s: float) -> bool:
        """True once simulated time reaches `t_s`; False when woken for new work or stopping."""
        clock = self.clock
        speed = getattr(clock, "speed", 1.0) if isinstance(clock, RealClock | ScaledClock) else 0
        while True:
            if self._stop.is_set():
                return False
            if self._wake.is_set():
                self._wake.clear()
                return False
            now = clock.now_s()
            if now >= t_s:
                return True
            if speed:
                # Short slices (20 ms of wall time) keep commands and close() responsive.
                clock.sleep_until(min(t_s, now + 0.02 * speed))
            else:
                # Any other clock (e.g. ManualClock) may never advance on its own: poll it.
                self._stop.wait(0.001)

    # --- receive side ---

    def _run_rx(self) -> None:
        buf = b""
        while (data := self._read_master()) is not None:
            if not data:
                continue
            if not self._reader_speed_matches() or self.clock.now_s() < self._silence_until_s:
                self.stats.input_bytes_ignored += len(data)
                continue
            buf = self._handle_input(buf + data)

    def _handle_input(self, buf: bytes) -> bytes:
        """Execute the complete UBX frames in `buf`; returns the unconsumed tail."""
        while True:
            j = buf.find(ubx.SYNC)
            if j < 0:
                self.stats.input_bytes_ignored += len(buf) - (1 if buf.endswith(b"\xb5") else 0)
                return buf[-1:] if buf.endswith(b"\xb5") else b""
            if j:
                self.stats.input_bytes_ignored += j
                buf = buf[j:]
            if len(buf) < ubx.HEADER_BYTES:
                return buf
            length = struct.unpack_from("<H", buf, 4)[0]
            end = ubx.HEADER_BYTES + length + ubx.CHECKSUM_BYTES
            if length > 1024:
                self.stats.input_bytes_ignored += 1
                buf = buf[1:]
                continue
            if len(buf) < end:
                return buf
            try:
                frame = ubx.parse_frame(buf[:end])
            except ubx.UbxError:
                self.stats.ubx_bad_checksum += 1
                buf = buf[1:]
                continue
            buf = buf[end:]
            self.stats.ubx_received += 1
            self._execute(frame)

    def _execute(self, frame: ubx.UbxFrame) -> None:
        with self._lock:
            reply = self._cfg.handle(frame)
            if reply.acked is True:
                self.stats.acks += 1
            elif reply.acked is False:
                self.stats.naks += 1
            elif not reply.frames:
                self.stats.ubx_ignored += 1
            if len(reply.frames) > (reply.acked is not None):
                self.stats.polls_answered += 1
            if reply.period_changed:
                self._period_s = self._cfg.meas_rate_ms / 1000.0
                self._period_changed = True
            new_baud = reply.new_baud
            now = self.clock.now_s()
            for k, data in enumerate(reply.frames):
                last = k == len(reply.frames) - 1
                after = (lambda: self._set_baud(new_baud)) if last and new_baud else None
                self._queue.append(_TxItem(data, now, counts_as_sentence=False, after=after))
            if new_baud and not reply.frames:
                self._baud = new_baud
        log.debug(
            "gps_emulator_command",
            msg_class=frame.msg_class,
            msg_id=frame.msg_id,
            acked=reply.acked,
        )
        self._wake.set()

    def _set_baud(self, baud: int) -> None:
        with self._lock:
            self._baud = baud

    # --- the pty's termios speed ---

    def _set_slave_speed(self, baud: int) -> None:
        attrs = termios.tcgetattr(self._slave)
        attrs[4] = attrs[5] = getattr(termios, f"B{baud}")
        termios.tcsetattr(self._slave, termios.TCSANOW, attrs)

    def _reader_speed_matches(self) -> bool:
        try:
            speed = termios.tcgetattr(self._master)[5]
        except (termios.error, OSError):
            return True
        return speed == getattr(termios, f"B{self._baud}", speed)


# --- standalone: python -m gyrogate.sim.gps ---------------------------------------------


_DESCRIPTION = (
    "A u-blox LEA-6S (firmware 7.03) on a pseudo-terminal: prints the pty's path, then writes "
    "NMEA (and UBX once configured) and answers UBX commands until Ctrl-C. Open the path like "
    "the receiver's UART, e.g. `gpsd -N -n <pty>`."
)


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario",
        default=None,
        help="drive of a shipped scenario (paper10, city30, long60, ...) or a TOML file; "
        "default: parked in Sofia with a fix",
    )
    parser.add_argument(
        "--rate-hz", type=float, default=1.0, help="navigation rate at power-up (Hz, 1..5)"
    )
    parser.add_argument(
        "--baud", type=int, default=9600, help="UART speed at power-up (default 9600)"
    )


def _build(args: argparse.Namespace) -> tuple[GpsEmulator, str]:
    from gyrogate.sim.standalone import clock_for

    source: GpsSource | None = None
    if args.scenario is not None:
        from gyrogate.sim.world import World

        source = World.from_scenario(args.scenario, seed=args.seed).gps_source()
    emulator = GpsEmulator(
        source, clock_for(args.speed), rate_hz=args.rate_hz, baud=args.baud, seed=args.seed or 0
    )
    return emulator, "u-blox LEA-6S on {port}; Ctrl-C stops it"


def main(argv: list[str] | None = None) -> int:
    from gyrogate.sim import standalone

    return standalone.main("gyrogate.sim.gps", _DESCRIPTION, _arguments, _build, argv)


if __name__ == "__main__":
    raise SystemExit(main())
