"""A u-blox LEON-G100 on a pseudo-terminal, its sockets bridged to real TCP connections.

`LeonEmulator` owns the master side of a real pty; the driver opens `.port` with pyserial as
it opens the modem's UART on the car. It answers the AT command set of docs/devices.md (sync,
echo, CMEE, CPIN, CREG/CGREG, CSQ, CGATT, UPSD/UPSDA/UPSND, UDNSRN, USOCR/USOSO/USOCO/USOWR/
USORD/USOCL/USOER, CFUN=16) and connects each AT socket to a real TCP socket on this machine.

Link model (the clock's simulated seconds): uplink bytes leave at `up_bps` (GPRS class 10,
CS-4: ~27 kbit/s) through a send buffer of `tx_buffer_bytes` (a write the buffer cannot take
whole is taken in part, `+USOWR: <s>,<n>`), downlink at `down_bps`; each direction adds half
of a round-trip time drawn uniformly in [rtt_min_s, rtt_max_s], order kept. `stats` counts
payload bytes and "wire" bytes (payload + 40 bytes of TCP/IP header per segment, a segment
being one AT write up and one TCP read down, at most 1460 bytes) both ways, and a 40-byte
ACK the other way for every segment (no delayed or piggybacked ACKs: an upper bound), and
each connection's handshake and close (SYN, SYN-ACK, ACK, FIN/ACK both ways: 7 x 40 bytes).

Faults, scripted by time (`faults=[LeonFault(t_s, kind, duration_s)]`) or injected while
running (`inject(kind, duration_s)`):
- "no_sim": CPIN answers SIM not inserted, the network is lost, for duration_s.
- "registration_lost": +CREG: 2, context and sockets dropped; back after duration_s.
- "pdp_dropped": +UUPSDD: 0 and every socket closed (+UUSOCL).
- "socket_closed": every TCP connection closed by the network (+UUSOCL).
- "error_replies": every command answers ERROR for duration_s.
- "no_reply": commands are read and ignored for duration_s.
- "garbage": n_bytes random bytes on the line.
- "reset": the modem reboots (silent for boot_s, then echo on, no context, no sockets).
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import itertools
import random
import re
import socket
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

from gyrogate.drivers.leon_g100.at import MAX_READ_BYTES, MAX_WRITE_BYTES
from gyrogate.log import get_logger
from gyrogate.sim.clock import Clock, RealClock
from gyrogate.sim.pty_device import PtyDevice

log = get_logger(__name__)

LeonFaultKind = Literal[
    "no_sim",
    "registration_lost",
    "pdp_dropped",
    "socket_closed",
    "error_replies",
    "no_reply",
    "garbage",
    "reset",
]
FAULT_KINDS: tuple[str, ...] = LeonFaultKind.__args__  # type: ignore[attr-defined]
TCP_IP_HEADER_BYTES = 40
MAX_SEGMENT_BYTES = 1460
N_SOCKETS = 7


@dataclass(frozen=True, slots=True, order=True)
class LeonFault:
    """One scripted fault at simulated time t_s (s); see the module docstring for kinds."""

    t_s: float
    kind: LeonFaultKind = field(compare=False)
    duration_s: float = field(default=0.0, compare=False)
    n_bytes: int = field(default=64, compare=False)


@dataclass(slots=True)
class LeonStats:
    commands: int = 0
    commands_ignored: int = 0
    error_replies: int = 0
    up_payload_bytes: int = 0
    up_wire_bytes: int = 0
    down_payload_bytes: int = 0
    down_wire_bytes: int = 0
    partial_writes: int = 0
    sockets_opened: int = 0
    sockets_closed_by_network: int = 0
    resets: int = 0
    garbage_bytes_injected: int = 0
    faults: int = 0


class _Socket:
    def __init__(self, sid: int) -> None:
        self.id = sid
        self.tcp: socket.socket | None = None
        self.rx = bytearray()  # arrived at the modem, not yet read by the host
        self.queued_up = 0  # bytes in the send buffer, not yet on the air
        self.last_up_s = 0.0  # when the previous uplink byte leaves
        self.last_up_arrival_s = 0.0
        self.last_down_arrival_s = 0.0
        self.last_down_s = 0.0
        self.closed = False
        self.remote_eof = False
        self.reader: threading.Thread | None = None


class LeonEmulator(PtyDevice):
    """A LEON-G100 on the master side of a pseudo-terminal.

    clock: simulated time (default RealClock()); link delays and fault times follow it.
    up_bps, down_bps: link rates (bit/s), default 27 000 up and 53 600 down.
    rtt_min_s, rtt_max_s: round-trip time range (s), default 0.5 .. 1.0.
    tx_buffer_bytes: the modem's send buffer per socket (bytes), default 4096.
    faults: scripted faults (LeonFault).
    hosts: names AT+UDNSRN resolves (default localhost -> 127.0.0.1); other names go to
        the OS resolver.
    boot_s: time a reset takes (s), default 2. registration_s: time to register after boot
        or after coverage returns (s), default 0.5. command_delay_s: time the modem takes to
        answer an ordinary command (s), default 0.005.
    seed: random seed (round-trip times, garbage).
    """

    def __init__(
        self,
        clock: Clock | None = None,
        *,
        up_bps: float = 27_000.0,
        down_bps: float = 53_600.0,
        rtt_min_s: float = 0.5,
        rtt_max_s: float = 1.0,
        tx_buffer_bytes: int = 4096,
        faults: Sequence[LeonFault] = (),
        hosts: dict[str, str] | None = None,
        boot_s: float = 2.0,
        registration_s: float = 0.5,
        command_delay_s: float = 0.005,
        seed: int = 0,
    ) -> None:
        self.clock: Clock = clock if clock is not None else RealClock()
        self.up_bps = up_bps
        self.down_bps = down_bps
        self.rtt_min_s = rtt_min_s
        self.rtt_max_s = rtt_max_s
        self.tx_buffer_bytes = tx_buffer_bytes
        self.hosts = {"localhost": "127.0.0.1", **(hosts or {})}
        self.boot_s = boot_s
        self.registration_s = registration_s
        self.command_delay_s = command_delay_s
        self.stats = LeonStats()
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._events: list[tuple[float, int, Callable[[], None]]] = []
        self._event_seq = itertools.count()
        self._wake = threading.Condition(self._lock)
        super().__init__(raw_master=True)
        for f in faults:
            self._schedule(f.t_s, lambda f=f: self._fault(f.kind, f.duration_s, f.n_bytes))
        self._power_on()
        # fault windows (simulated s)
        self._no_sim_until = -1.0
        self._no_coverage_until = -1.0
        self._errors_until = -1.0
        self._silent_until = -1.0

    # --- life cycle ---------------------------------------------------------------------

    def _thread_targets(self) -> Sequence[tuple[Callable[[], None], str]]:
        return ((self._run_rx, "gyrogate-leon-emu-rx"), (self._run_events, "gyrogate-leon-emu-ev"))

    def _wake_threads(self) -> None:
        with self._wake:
            self._wake.notify_all()
        with self._lock:
            for s in self._sockets.values():
                self._drop_tcp(s)

    # --- state --------------------------------------------------------------------------

    def _power_on(self) -> None:
        self.echo = True
        self.cmee = 0
        self.creg_n = 0
        self.cgreg_n = 0
        self.attached = False
        self.pdp_active = False
        self.ip = "0.0.0.0"
        self.pdp_params: dict[int, str] = {}
        self._sockets: dict[int, _Socket] = getattr(self, "_sockets", {})
        self._last_errno = 0
        self._registered_at = self.clock.now_s() + self.registration_s
        self._booting_until = getattr(self, "_booting_until", -1.0)

    def _registered(self, now: float) -> bool:
        return (
            now >= self._registered_at
            and now >= self._no_coverage_until
            and now >= self._no_sim_until
        )

    def _creg_stat(self, now: float) -> int:
        if now < self._no_sim_until:
            return 0
        return 1 if self._registered(now) else 2

    def status(self) -> dict[str, object]:
        with self._lock:
            now = self.clock.now_s()
            return {
                "registered": self._registered(now),
                "pdp_active": self.pdp_active,
                "sockets": sorted(self._sockets),
            }

    # --- events -------------------------------------------------------------------------

    def _schedule(self, t_s: float, fn: Callable[[], None]) -> None:
        with self._wake:
            heapq.heappush(self._events, (t_s, next(self._event_seq), fn))
            self._wake.notify_all()

    def _run_events(self) -> None:
        while not self._stop.is_set():
            with self._wake:
                now = self.clock.now_s()
                due: list[Callable[[], None]] = []
                while self._events and self._events[0][0] <= now:
                    due.append(heapq.heappop(self._events)[2])
                if not due:
                    # poll: the clock may be scaled or stepped by hand
                    self._wake.wait(0.005)
                    continue
            for fn in due:
                try:
                    fn()
                except Exception:
                    log.exception("leon_emu.event_failed")

    def inject(self, kind: str, duration_s: float = 0.0, n_bytes: int = 64) -> None:
        """Inject a fault now (thread-safe)."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r} (known: {', '.join(FAULT_KINDS)})")
        self._schedule(self.clock.now_s(), lambda: self._fault(kind, duration_s, n_bytes))

    def _fault(self, kind: str, duration_s: float, n_bytes: int) -> None:
        self.stats.faults += 1
        log.info("leon_emu.fault", kind=kind, duration_s=duration_s)
        with self._lock:
            now = self.clock.now_s()
            if kind in ("registration_lost", "no_sim"):
                if kind == "no_sim":
                    self._no_sim_until = now + duration_s
                self._no_coverage_until = now + duration_s
                if self.creg_n:
                    self._urc(f"+CREG: {self._creg_stat(now)}")
                self._drop_context()
                self._schedule(now + duration_s + 1e-6, self._coverage_back)
            elif kind == "pdp_dropped":
                self._drop_context()
            elif kind == "socket_closed":
                for s in list(self._sockets.values()):
                    self._network_close(s)
            elif kind == "error_replies":
                self._errors_until = now + duration_s
            elif kind == "no_reply":
                self._silent_until = now + duration_s
            elif kind == "garbage":
                noise = bytes(self._rng.randrange(256) for _ in range(n_bytes))
                self.stats.garbage_bytes_injected += len(noise)
                self._out(noise)
            elif kind == "reset":
                self._reset()

    def _coverage_back(self) -> None:
        with self._lock:
            now = self.clock.now_s()
            if self._registered(now) and self.creg_n:
                self._urc("+CREG: 1")

    def _drop_context(self) -> None:
        was = self.pdp_active
        self.pdp_active = False
        self.attached = self._registered(self.clock.now_s()) and self.attached
        for s in list(self._sockets.values()):
            self._network_close(s)
        # A context lost takes the socket table with it.
        self._sockets.clear()
        if was:
            self._urc("+UUPSDD: 0")

    def _reset(self) -> None:
        self.stats.resets += 1
        for s in list(self._sockets.values()):
            self._drop_tcp(s)
        self._sockets.clear()
        self._booting_until = self.clock.now_s() + self.boot_s
        self._power_on()
        self._registered_at = self._booting_until + self.registration_s

    # --- output -------------------------------------------------------------------------

    def _out(self, data: bytes) -> None:
        if not self._stop.is_set():
            self._write_master(data, wait=True)

    def _line(self, text: str) -> None:
        self._out(b"\r\n" + text.encode("latin-1") + b"\r\n")

    def _urc(self, text: str) -> None:
        with self._lock:
            if self.clock.now_s() < self._booting_until:
                return
            self._line(text)

    # --- command input ------------------------------------------------------------------

    def _read_exact(self, buf: bytearray, n: int) -> bytes | None:
        while len(buf) < n:
            chunk = self._read_some()
            if chunk is None:
                return None
            buf += chunk
        data = bytes(buf[:n])
        del buf[:n]
        return data

    def _read_some(self) -> bytes | None:
        while (chunk := self._read_master()) is not None:
            if chunk:
                return chunk
        return None

    def _run_rx(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            cr = buf.find(b"\r")
            if cr < 0:
                chunk = self._read_some()
                if chunk is None:
                    return
                buf += chunk
                continue
            raw = bytes(buf[:cr]).lstrip(b"\n")
            del buf[: cr + 1]
            text = raw.decode("latin-1").strip()
            if not text:
                continue
            now = self.clock.now_s()
            if now < self._booting_until or now < self._silent_until:
                self.stats.commands_ignored += 1
                continue
            self.stats.commands += 1
            if self.echo:
                self._out(raw + b"\r")
            if self.command_delay_s:
                self.clock.sleep_until(now + self.command_delay_s)
            try:
                self._command(text, buf)
            except Exception:
                log.exception("leon_emu.command_failed", command=text)
                self._line("ERROR")

    def _error(self, text: str) -> None:
        self.stats.error_replies += 1
        if self.cmee == 2:
            self._line(f"+CME ERROR: {text}")
        elif self.cmee == 1:
            self._line("+CME ERROR: 100")
        else:
            self._line("ERROR")

    def _ok(self, *lines: str) -> None:
        for line in lines:
            self._line(line)
        self._line("OK")

    def _command(self, text: str, buf: bytearray) -> None:
        now = self.clock.now_s()
        up = text.upper()
        if now < self._errors_until:
            self.stats.error_replies += 1
            self._line("ERROR")
            return
        if not up.startswith("AT"):
            self._line("ERROR")
            return
        body = text[2:]
        ubody = body.upper()
        if ubody == "":
            return self._ok()
        if ubody in ("E0", "E1"):
            self.echo = ubody == "E1"
            return self._ok()
        if m := re.fullmatch(r"\+CMEE=([012])", ubody):
            self.cmee = int(m.group(1))
            return self._ok()
        if ubody == "+CPIN?":
            if now < self._no_sim_until:
                return self._error("SIM not inserted")
            return self._ok("+CPIN: READY")
        if m := re.fullmatch(r"\+(C|CG)REG=([012])", ubody):
            setattr(self, "creg_n" if m.group(1) == "C" else "cgreg_n", int(m.group(2)))
            return self._ok()
        if m := re.fullmatch(r"\+(C|CG)REG\?", ubody):
            n = self.creg_n if m.group(1) == "C" else self.cgreg_n
            return self._ok(f"+{m.group(1)}REG: {n},{self._creg_stat(now)}")
        if ubody == "+CSQ":
            return self._ok("+CSQ: 17,0" if self._registered(now) else "+CSQ: 99,99")
        if ubody == "+CGATT?":
            return self._ok(f"+CGATT: {int(self.attached)}")
        if m := re.fullmatch(r"\+CGATT=([01])", ubody):
            if m.group(1) == "1":
                if not self._registered(now):
                    return self._error("GPRS services not allowed")
                self.clock.sleep_until(now + 0.2)
                self.attached = True
            else:
                self.attached = False
            return self._ok()
        if m := re.fullmatch(r"\+UPSD=0,(\d+),(.*)", body, re.IGNORECASE):
            self.pdp_params[int(m.group(1))] = m.group(2).strip('"')
            return self._ok()
        if m := re.fullmatch(r"\+UPSDA=0,([34])", ubody):
            if m.group(1) == "4":
                self.pdp_active = False
                return self._ok()
            if not (self._registered(now) and self.attached and self.pdp_params.get(1)):
                return self._error("operation not allowed")
            self.clock.sleep_until(now + self._rtt() * 2)
            self.pdp_active = True
            self.ip = f"10.{self._rng.randrange(256)}.{self._rng.randrange(256)}.7"
            return self._ok()
        if m := re.fullmatch(r"\+UPSND=0,([018])", ubody):
            p = int(m.group(1))
            value = (
                f'"{self.ip if self.pdp_active else "0.0.0.0"}"'
                if p == 0
                else (str(int(self.pdp_active)) if p == 8 else '"0.0.0.0"')
            )
            return self._ok(f"+UPSND: 0,{p},{value}")
        if m := re.fullmatch(r'\+UDNSRN=0,"([^"]+)"', body, re.IGNORECASE):
            if not self.pdp_active:
                return self._error("operation not allowed")
            self.clock.sleep_until(now + self._rtt())
            name = m.group(1)
            ip = self.hosts.get(name.lower())
            if ip is None:
                try:
                    ip = socket.gethostbyname(name)
                except OSError:
                    return self._error("unknown host")
            return self._ok(f'+UDNSRN: "{ip}"')
        if m := re.fullmatch(r"\+USOCR=(6|17)", ubody):
            if m.group(1) != "6":
                return self._error("operation not supported")
            free = [i for i in range(N_SOCKETS) if i not in self._sockets]
            if not free:
                return self._error("no more sockets")
            self._sockets[free[0]] = _Socket(free[0])
            return self._ok(f"+USOCR: {free[0]}")
        if m := re.fullmatch(r"\+USOSO=(\d+),(\d+),(\d+),(\d+)", ubody):
            return self._ok() if int(m.group(1)) in self._sockets else self._error("bad socket")
        if m := re.fullmatch(r'\+USOCO=(\d+),"([0-9.]+)",(\d+)', body, re.IGNORECASE):
            return self._connect(int(m.group(1)), m.group(2), int(m.group(3)), now)
        if m := re.fullmatch(r"\+USOWR=(\d+),(\d+)", ubody):
            return self._write(int(m.group(1)), int(m.group(2)), buf)
        if m := re.fullmatch(r"\+USORD=(\d+),(\d+)", ubody):
            return self._read(int(m.group(1)), int(m.group(2)))
        if m := re.fullmatch(r"\+USOCL=(\d+)", ubody):
            with self._lock:
                s = self._sockets.pop(int(m.group(1)), None)
                if s is None:
                    return self._error("operation not allowed")
                self._drop_tcp(s)
            return self._ok()
        if ubody == "+USOER":
            return self._ok(f"+USOER: {self._last_errno}")
        if ubody == "+CFUN=16":
            self._ok()
            with self._lock:
                self._reset()
            return None
        return self._line("ERROR")

    # --- sockets ------------------------------------------------------------------------

    def _rtt(self) -> float:
        return self._rng.uniform(self.rtt_min_s, self.rtt_max_s)

    def _connect(self, sid: int, ip: str, port: int, now: float) -> None:
        s = self._sockets.get(sid)
        if s is None or s.tcp is not None:
            self._last_errno = 107
            return self._error("operation not allowed")
        if not self.pdp_active:
            self._last_errno = 113
            return self._error("operation not allowed")
        try:
            tcp = socket.create_connection((ip, port), timeout=5.0)
        except OSError as exc:
            self._last_errno = 111 if isinstance(exc, ConnectionRefusedError) else 110
            return self._error("operation not allowed")
        tcp.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        tcp.settimeout(None)
        self.clock.sleep_until(now + self._rtt() * 1.5)  # SYN, SYN-ACK, ACK
        with self._lock:
            if self._sockets.get(sid) is not s or not self.pdp_active:
                tcp.close()
                self._last_errno = 104
                return self._error("operation not allowed")
            s.tcp = tcp
            s.last_up_s = s.last_down_s = self.clock.now_s()
            self.stats.sockets_opened += 1
            # The connection's own segments, billed like any: SYN and its ACK up, SYN-ACK
            # down; FIN, ACK both ways at its end (counted now: every socket ends).
            self.stats.up_wire_bytes += 4 * TCP_IP_HEADER_BYTES
            self.stats.down_wire_bytes += 3 * TCP_IP_HEADER_BYTES
            s.reader = threading.Thread(
                target=self._tcp_reader,
                args=(s, tcp),
                name=f"gyrogate-leon-emu-s{sid}",
                daemon=True,
            )
            s.reader.start()
        self._ok()

    def _write(self, sid: int, length: int, buf: bytearray) -> None:
        s = self._sockets.get(sid)
        if s is None or s.tcp is None or s.closed or not 1 <= length <= MAX_WRITE_BYTES:
            self._last_errno = 107 if s is None or s.closed else 0
            return self._error("operation not allowed")
        self._out(b"\r\n@")
        data = self._read_exact(buf, length)
        if data is None:
            return None
        with self._lock:
            if s.closed:
                self._last_errno = 107
                return self._error("operation not allowed")
            taken = max(0, min(len(data), self.tx_buffer_bytes - s.queued_up))
            if taken < len(data):
                self.stats.partial_writes += 1
            if taken:
                self._send_up(s, data[:taken])
        self._ok(f"+USOWR: {sid},{taken}")
        return None

    def _send_up(self, s: _Socket, data: bytes) -> None:
        now = self.clock.now_s()
        s.queued_up += len(data)
        wire = len(data) + TCP_IP_HEADER_BYTES
        self.stats.up_payload_bytes += len(data)
        self.stats.up_wire_bytes += wire
        self.stats.down_wire_bytes += TCP_IP_HEADER_BYTES  # the peer's ACK
        s.last_up_s = max(now, s.last_up_s) + wire * 8.0 / self.up_bps
        departed = s.last_up_s
        arrival = max(departed + self._rtt() / 2, s.last_up_arrival_s)
        s.last_up_arrival_s = arrival

        def leave() -> None:
            with self._lock:
                s.queued_up -= len(data)

        def arrive() -> None:
            tcp = s.tcp
            if tcp is None or s.closed:
                return
            try:
                tcp.sendall(data)
            except OSError:
                self._network_close(s)

        self._schedule(departed, leave)
        self._schedule(arrival, arrive)

    def _tcp_reader(self, s: _Socket, tcp: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                data = tcp.recv(MAX_SEGMENT_BYTES)
            except OSError:
                data = b""
            with self._lock:
                if s.tcp is not tcp:
                    return
                now = self.clock.now_s()
                wire = len(data) + TCP_IP_HEADER_BYTES
                if data:
                    # our ACK of this segment takes its share of the slow uplink
                    s.last_up_s = max(now, s.last_up_s) + TCP_IP_HEADER_BYTES * 8.0 / self.up_bps
                    self.stats.up_wire_bytes += TCP_IP_HEADER_BYTES
                s.last_down_s = max(now + self._rtt() / 2, s.last_down_s) + (
                    wire * 8.0 / self.down_bps
                )
                at = s.last_down_s
                self.stats.down_payload_bytes += len(data)
                self.stats.down_wire_bytes += wire
            if not data:
                self._schedule(at, lambda: self._network_close(s))
                return
            self._schedule(at, lambda d=data: self._arrive_down(s, d))

    def _arrive_down(self, s: _Socket, data: bytes) -> None:
        with self._lock:
            if s.closed or self._sockets.get(s.id) is not s:
                return
            s.rx += data
            self._urc(f"+UUSORD: {s.id},{len(s.rx)}")

    def _read(self, sid: int, length: int) -> None:
        with self._lock:
            s = self._sockets.get(sid)
            if s is None or not 1 <= length <= MAX_READ_BYTES:
                self._last_errno = 107
                return self._error("operation not allowed")
            data = bytes(s.rx[:length])
            del s.rx[:length]
            head = f'+USORD: {sid},{len(data)},"'.encode()
            self._out(b"\r\n" + head + data + b'"\r\n\r\nOK\r\n')
        return None

    def _network_close(self, s: _Socket) -> None:
        with self._lock:
            if s.closed or self._sockets.get(s.id) is not s:
                return
            s.closed = True
            self._last_errno = 104
            self._drop_tcp(s)
            self.stats.sockets_closed_by_network += 1
            self._urc(f"+UUSOCL: {s.id}")

    def _drop_tcp(self, s: _Socket) -> None:
        s.closed = True
        tcp, s.tcp = s.tcp, None
        if tcp is not None:
            with contextlib.suppress(OSError):
                tcp.shutdown(socket.SHUT_RDWR)
            tcp.close()


# --- standalone: python -m gyrogate.sim.leon_g100 ---------------------------------------


_DESCRIPTION = (
    "A u-blox LEON-G100 GPRS modem on a pseudo-terminal: prints the pty's path, then answers "
    "AT commands until Ctrl-C; its sockets (AT+USOCR/USOCO) are real TCP connections from "
    "this machine. Try `picocom -c <pty>` and type AT."
)


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME=IP",
        help="a name AT+UDNSRN resolves (repeatable; localhost is 127.0.0.1; other names go "
        "to this machine's resolver)",
    )
    parser.add_argument(
        "--rtt-ms",
        type=float,
        nargs=2,
        default=(500.0, 1000.0),
        metavar=("MIN", "MAX"),
        help="round-trip time range of the link (ms, default 500 1000)",
    )


def _build(args: argparse.Namespace) -> tuple[LeonEmulator, str]:
    from gyrogate.sim.standalone import clock_for

    hosts: dict[str, str] = {}
    for item in args.host:
        name, sep, ip = item.partition("=")
        if not sep or not name or not ip:
            raise ValueError(f"--host {item!r}: expected NAME=IP")
        hosts[name] = ip
    rtt_min_ms, rtt_max_ms = args.rtt_ms
    if not 0 <= rtt_min_ms <= rtt_max_ms:
        raise ValueError(f"--rtt-ms {rtt_min_ms:g} {rtt_max_ms:g}: need 0 <= MIN <= MAX")
    emulator = LeonEmulator(
        clock_for(args.speed),
        rtt_min_s=rtt_min_ms / 1000.0,
        rtt_max_s=rtt_max_ms / 1000.0,
        hosts=hosts,
        seed=args.seed or 0,
    )
    return emulator, "u-blox LEON-G100 on {port}; Ctrl-C stops it"


def main(argv: list[str] | None = None) -> int:
    from gyrogate.sim import standalone

    return standalone.main("gyrogate.sim.leon_g100", _DESCRIPTION, _arguments, _build, argv)


if __name__ == "__main__":
    raise SystemExit(main())
