"""A register-level ADIS16405 behind the `spidev.SpiDev` interface.

`FakeSpiDev` behaves like the part on a real SPI bus, as the datasheet describes it:

- 16-bit frames, SPI mode 3, MSB first. A transfer in another mode, LSB first, with SCLK above
  2 MHz (300 kHz in the low-power sample rates, 1 MHz for a burst) or with an odd number of
  bytes returns corrupted words, executes nothing, and latches DIAG_STAT bit 3 (SPI failure).
  Like a freshly opened spidev, it starts in mode 0 at 125 MHz: the user must set mode 3 and a
  clock, as on the car.
- One frame of read latency, kept across transfers: the first frame of a transfer returns the
  answer to the last frame of the previous one.
- Burst read: the frame `0x3E00`, then 12 words with chip select held (SUPPLY, gyro, accel,
  magnetometer, TEMP, AUX_ADC). A transfer that ends early ends the burst.
- Writes one byte per frame. SMPL_PRD restarts the internal sample clock at its new period;
  SENS_AVG sets the gyro range (the LSB) and the 2^B-tap averaging; GLOB_CMD autonull (the
  present gyro output goes into X/Y/ZGYRO_OFF), software reset (defaults, ~170 ms busy);
  MSC_CTRL bit 10 self-test (clears itself after ~35 ms, result in DIAG_STAT).
- ND (bit 15) only when a new internal sample exists since that register was last read (a
  burst clears them all); EA (bit 14) when a DIAG_STAT flag is latched; DIAG_STAT clears on
  read; quantization to the LSB, 14-bit saturation latching the over-range flag; the supply
  flags below 4.75 V or above 5.25 V.

The internal sample clock follows `clock`: sample k is taken at `t0 + k * period` and what a
reader sees at time t is the latest sample, floor((t - t0) / period). The source is asked
for the (at most 2^B) sample instants the filter needs, in increasing time, so a reader
polling slower than the sensor costs one source call per tap, not one per internal sample.

Precomputed mode (`precompute(duration_s)`): the source is asked for every internal sample of
the next `duration_s` at once, and the filtered, quantized register words of those samples
are kept in arrays (worked out with numpy, to the bit what the streaming model gives, but
for a few samples after a change to more filter taps: the streaming filter refills from the
samples it holds, the table's has them all); a
burst is then served by the sample's index, so the emulator costs a reader almost nothing
and a benchmark measures the reader. Everything else (register access, ND, EA and DIAG_STAT,
the SPI limits, faults, a changed configuration) behaves as in streaming mode; rewriting
SMPL_PRD with the period it already has keeps the sample clock's phase while a table is
kept, so that configuring the part after `precompute` does not move its samples. Past the
table's end the source streams again.

Faults are methods (`unplug`, `replug`, `set_stuck`, `set_alarm`, `set_supply`,
`fail_self_test`) or a script of `(t_s, action, *args)` events run when the clock passes
`t_s`: `"unplug"` / `"no_device"` (all-ones words), `"replug"` (start-up ~220 ms reading zeros
and ignoring commands, then the registers at their defaults), `"stuck"` / `"unstick"`
(outputs frozen, ND still ticking), `"alarm", bits` (DIAG_STAT bits held set; 0 clears),
`"supply", volts` (None: back to the source's), `"self_test_fail", bits` (None: pass).
"""

from __future__ import annotations

import math
import random
import threading
from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from gyrogate.drivers.adis16405 import registers as r

from .clock import Clock, RealClock
from .source import ImuSource, RestingImu

_DEFAULTS = {
    r.MSC_CTRL: r.MSC_CTRL_DEFAULT,
    r.SMPL_PRD: 0x0001,
    r.SENS_AVG: 0x0402,
    r.XMAGN_SIF: 0x0800,
    r.YMAGN_SIF: 0x0800,
    r.ZMAGN_SIF: 0x0800,
}
_READ_ONLY = {*r.BURST_REGISTERS, r.FLASH_CNT, r.DIAG_STAT, r.PROD_ID}
_OUTPUT_INDEX = {addr: i for i, addr in enumerate(r.BURST_REGISTERS)}
_RANGE_BY_BITS = {bits: rng for rng, bits in r.SENS_AVG_RANGE_BITS.items()}
_DIAG_SUPPLY_LOW = 1 << 0
_DIAG_SUPPLY_HIGH = 1 << 1
_DIAG_SPI_FAIL = 1 << 3
_DIAG_OVER_RANGE = 1 << 4
_DIAG_SELF_TEST = 1 << 5
DEFAULT_SELF_TEST_FAILURE = _DIAG_SELF_TEST | 1 << 12  # X gyro
FAULT_ACTIONS = (
    "unplug",
    "no_device",
    "replug",
    "stuck",
    "unstick",
    "alarm",
    "supply",
    "self_test_fail",
)
NORMAL_MAX_HZ = 2_000_000
LOW_POWER_MAX_HZ = 300_000
BURST_MAX_HZ = 1_000_000
_SIGNED14_MIN, _SIGNED14_MAX = -(1 << 13), (1 << 13) - 1
_SIGNED12_MIN, _SIGNED12_MAX = -(1 << 11), (1 << 11) - 1


def _sext(value: int, bits: int) -> int:
    half = 1 << (bits - 1)
    return ((value & ((1 << bits) - 1)) ^ half) - half


class FakeSpiDev:
    """Drop-in for `spidev.SpiDev` with an ADIS16405 on the bus.

    Parameters (all optional):
    - `bus`, `device`: open at once, like `spidev.SpiDev(bus, device)`.
    - `source`: what the sensing elements measure (default: level, at rest, 25 C).
    - `clock`: simulated time for the sample clock and fault script (default: real time).
    - `seed`: for the bit errors of transfers that break the SPI limits (default 0).
    - `faults`: a script of `(t_s, action, *args)` events, see the module docstring.
    """

    def __init__(
        self,
        bus: int | None = None,
        device: int | None = None,
        *,
        source: ImuSource | None = None,
        clock: Clock | None = None,
        seed: int = 0,
        faults: Iterable[Sequence[Any]] = (),
    ) -> None:
        self.source: ImuSource = source if source is not None else RestingImu()
        self.clock: Clock = clock if clock is not None else RealClock()
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self.mode = 0
        self.max_speed_hz = 125_000_000
        self.bits_per_word = 8
        self.lsbfirst = False
        self.cshigh = False
        self.threewire = False
        self.loop = False
        self.no_cs = False
        self._open_bus: tuple[int, int] | None = None
        self._script = sorted((tuple(ev) for ev in faults), key=lambda ev: float(ev[0]))
        for ev in self._script:
            if len(ev) < 2 or ev[1] not in FAULT_ACTIONS:
                raise ValueError(
                    f"fault event {ev!r}: expected (t_s, action, *args) with action one of "
                    f"{', '.join(FAULT_ACTIONS)}"
                )
        self._next_fault_t = float(self._script[0][0]) if self._script else math.inf
        self.transfers = 0
        self.frames = 0
        self._table: _Table | None = None
        self._gen = 0  # bumped by whatever changes how samples become words
        self._lazy_row = -1  # table row served by the fast path, not yet in _fields/_avg
        self._burst_k: int | None = -1  # k of the last burst while every ND was cleared by it
        # Fault state that survives a power cycle (it belongs to the world, not the part).
        self._present = True
        self._stuck = False
        self._alarm_bits = 0
        self._supply_override: float | None = None
        self._self_test_failure = 0
        self._power_up(self.clock.now_s(), ready_after_s=0.0)
        if bus is not None:
            self.open(bus, 0 if device is None else device)

    # --- spidev interface ---------------------------------------------------------------------

    def open(self, bus: int, device: int) -> None:
        self._open_bus = (bus, device)

    def close(self) -> None:
        self._open_bus = None

    def fileno(self) -> int:
        return -1

    def xfer2(
        self,
        values: Sequence[int],
        speed_hz: int = 0,
        delay_usec: int = 0,
        bits_per_word: int = 0,
    ) -> list[int]:
        """One transfer with chip select held for all of `values` (bytes)."""
        if self._open_bus is None:
            raise OSError(9, "Bad file descriptor (FakeSpiDev not opened)")
        with self._lock:
            table = self._table
            if table is not None and len(values) == _BURST_BYTES and values[0] == _BURST_HI:
                rx = self._serve_burst(table, speed_hz or self.max_speed_hz, bits_per_word)
                if rx is not None:
                    return rx
            return self._transfer(values, speed_hz or self.max_speed_hz, bits_per_word)

    def xfer(
        self,
        values: Sequence[int],
        speed_hz: int = 0,
        delay_usec: int = 0,
        bits_per_word: int = 0,
    ) -> list[int]:
        return self.xfer2(values, speed_hz, delay_usec, bits_per_word)

    def xfer3(
        self,
        values: Sequence[int],
        speed_hz: int = 0,
        delay_usec: int = 0,
        bits_per_word: int = 0,
    ) -> list[int]:
        return self.xfer2(values, speed_hz, delay_usec, bits_per_word)

    def readbytes(self, n: int) -> list[int]:
        return self.xfer2([0] * n)

    def writebytes(self, values: Sequence[int]) -> None:
        self.xfer2(values)

    def writebytes2(self, values: Sequence[int]) -> None:
        self.xfer2(list(values))

    # --- faults -------------------------------------------------------------------------------

    def unplug(self) -> None:
        """The part leaves the bus: every word reads all ones."""
        self._present = False

    def replug(self, at_s: float | None = None) -> None:
        """The part comes back (at `at_s`, default now): ~220 ms start-up, then its registers
        at their defaults."""
        self._present = True
        self._power_up(self.clock.now_s() if at_s is None else at_s, ready_after_s=r.STARTUP_S)

    def set_stuck(self, stuck: bool = True) -> None:
        """Freeze the output values (ND keeps ticking, as when a sensing element hangs)."""
        self._sync()
        self._stuck = stuck

    def set_alarm(self, bits: int) -> None:
        """Hold DIAG_STAT `bits` set (re-latched on every sample); 0 stops."""
        self._alarm_bits = bits & 0xFFFF
        self._diag |= self._alarm_bits

    def set_supply(self, volts: float | None) -> None:
        """Override the supply voltage (V); None returns to the source's."""
        self._sync()
        self._supply_override = volts
        self._gen += 1
        self._requantize(self.clock.now_s())

    def fail_self_test(self, bits: int | None = DEFAULT_SELF_TEST_FAILURE) -> None:
        """Make the next self-tests report `bits` in DIAG_STAT (None: pass again)."""
        self._self_test_failure = 0 if bits is None else (bits | _DIAG_SELF_TEST) & 0xFFFF

    def _run_faults(self, now: float) -> None:
        while self._script and float(self._script[0][0]) <= now:
            t_s, action, *args = self._script.pop(0)
            self._apply(str(action), args, float(t_s))
        self._next_fault_t = float(self._script[0][0]) if self._script else math.inf

    def _apply(self, action: str, args: list[Any], t_s: float) -> None:
        if action in ("unplug", "no_device"):
            self.unplug()
        elif action == "replug":
            self.replug(at_s=t_s)
        elif action == "stuck":
            self.set_stuck(True)
        elif action == "unstick":
            self.set_stuck(False)
        elif action == "alarm":
            self.set_alarm(int(args[0]) if args else 1 << 8)
        elif action == "supply":
            self.set_supply(args[0] if args else None)
        elif action == "self_test_fail":
            self.fail_self_test(args[0] if args else DEFAULT_SELF_TEST_FAILURE)
        else:
            raise ValueError(f"unknown FakeSpiDev fault action {action!r}")

    # --- the part -----------------------------------------------------------------------------

    def _power_up(self, now: float, ready_after_s: float) -> None:
        self._regs = dict(_DEFAULTS)
        self._ready_t = now + ready_after_s
        self._pending = 0
        self._diag = self._alarm_bits
        self._self_test_end = math.inf
        self._gyro_lsb = r.GYRO_DPS_PER_LSB[300]
        self._taps = 4
        self._period_s = r.SMPL_PRD_BASE_FAST_S * 2
        # Sample k is taken at _t0 + (k - _k0) * period; a fresh part starts counting at 0.
        self._t0 = self._ready_t
        self._k0 = 0
        self._k_cached = -1
        self._last_read = [-1] * r.BURST_WORDS
        self._burst_k = -1
        self._lazy_row = -1
        self._gen += 1
        self._window: deque[tuple[int, tuple[float, ...], bool]] = deque()
        self._avg: tuple[float, ...] = (0.0,) * 11
        self._mag_ok = True
        self._fields = [0] * r.BURST_WORDS

    def _sample_index(self, now: float) -> int:
        return self._k0 + math.floor((now - self._t0) / self._period_s)

    def _restart_sample_clock(self, now: float) -> None:
        period_s = (
            r.SMPL_PRD_BASE_SLOW_S if self._regs[r.SMPL_PRD] & 0x80 else r.SMPL_PRD_BASE_FAST_S
        ) * ((self._regs[r.SMPL_PRD] & 0x7F) + 1)
        k = self._sample_index(now)
        if self._table is not None:
            if period_s == self._period_s:
                return  # precomputed: the same period keeps the table's samples (docstring)
            # The filter's history holds the table's tail, ahead of the new clock's samples.
            while self._window and self._window[-1][0] > k:
                self._window.pop()
        self._t0, self._k0 = now, k
        self._period_s = period_s

    def _low_power(self) -> bool:
        prd = self._regs[r.SMPL_PRD]
        return bool(prd & 0x80) or (prd & 0x7F) >= 0x0A

    def _refresh(self, now: float) -> int:
        """Bring the outputs to the latest internal sample; returns its index."""
        if now >= self._self_test_end:
            self._finish_self_test()
        k = self._sample_index(now)
        if k == self._k_cached:
            return k
        self._k_cached = k
        self._lazy_row = -1
        if self._stuck:
            return k
        table = self._table
        if table is not None and table.serves(self, k):
            self._load_row(table, k - table.j0, latch=True)
            return k
        taps = self._taps
        window = self._window
        first = max(k - taps + 1, self._k0, window[-1][0] + 1 if window else -(1 << 62))
        for j in range(first, k + 1):
            window.append((j, *self._reading(self._t0 + (j - self._k0) * self._period_s)))
        while window and window[0][0] <= k - taps:
            window.popleft()
        if not window:
            return k
        if len(window) == 1:
            self._avg = window[0][1]
        else:
            n = len(window)
            self._avg = tuple(sum(col) / n for col in zip(*(w[1] for w in window), strict=True))
        self._mag_ok = window[-1][2]
        self._quantize()
        return k

    def _reading(self, t_s: float) -> tuple[tuple[float, ...], bool]:
        """The 11 values (gyro, accel, mag, temp, supply; mag zero when lost) and whether the
        magnetometer gave something, of the sample at `t_s`: from the table when it covers
        `t_s` (the source has already been asked for those times), else from the source."""
        table = self._table
        if table is not None and t_s <= table.t_end_s:
            m = min(len(table.values) - 1, max(0, round((t_s - table.t_first_s) / table.period_s)))
            return tuple(table.values[m].tolist()), bool(table.mag_ok[m])
        reading = self.source.sample(t_s)
        mag = reading.mag_gauss
        ok = mag is not None
        mx, my, mz = mag if ok else (0.0, 0.0, 0.0)
        g, a = reading.gyro_dps, reading.accel_g
        values = (g[0], g[1], g[2], a[0], a[1], a[2], mx, my, mz, reading.temp_c, reading.supply_v)
        return values, ok

    def _quantize(self) -> None:
        v = self._avg
        regs = self._regs
        diag = self._alarm_bits
        supply = self._supply_override if self._supply_override is not None else v[10]
        if supply < 4.75:
            diag |= _DIAG_SUPPLY_LOW
        elif supply > 5.25:
            diag |= _DIAG_SUPPLY_HIGH
        fields = self._fields
        fields[0] = max(0, min(0x3FFF, round(supply / r.SUPPLY_V_PER_LSB)))
        over = False
        off = r.GYRO_OFF_DPS_PER_LSB
        lsb = self._gyro_lsb
        for i, (value, scale) in enumerate(
            (
                (v[0] + _sext(regs.get(r.XGYRO_OFF, 0), r.GYRO_OFF_BITS) * off, lsb),
                (v[1] + _sext(regs.get(r.YGYRO_OFF, 0), r.GYRO_OFF_BITS) * off, lsb),
                (v[2] + _sext(regs.get(r.ZGYRO_OFF, 0), r.GYRO_OFF_BITS) * off, lsb),
                (v[3], r.ACCEL_G_PER_LSB),
                (v[4], r.ACCEL_G_PER_LSB),
                (v[5], r.ACCEL_G_PER_LSB),
                (v[6], r.MAG_GAUSS_PER_LSB),
                (v[7], r.MAG_GAUSS_PER_LSB),
                (v[8], r.MAG_GAUSS_PER_LSB),
            ),
            start=1,
        ):
            q = round(value / scale)
            if q > _SIGNED14_MAX:
                q, over = _SIGNED14_MAX, True
            elif q < _SIGNED14_MIN:
                q, over = _SIGNED14_MIN, True
            fields[i] = q & 0x3FFF
        if not self._mag_ok:
            fields[7] = fields[8] = fields[9] = 0
        t = round((v[9] - r.TEMP_C_AT_ZERO) / r.TEMP_C_PER_LSB)
        fields[10] = max(_SIGNED12_MIN, min(_SIGNED12_MAX, t)) & 0x0FFF
        fields[11] = 0
        if over:
            diag |= _DIAG_OVER_RANGE
        self._diag |= diag

    def _finish_self_test(self) -> None:
        self._self_test_end = math.inf
        self._regs[r.MSC_CTRL] &= ~r.MSC_CTRL_SELF_TEST & 0xFFFF
        self._diag |= self._self_test_failure

    def _burst_words(self, now: float) -> list[int]:
        k = self._refresh(now)
        ea = r.FLAG_EA if self._diag else 0
        last = self._last_read
        words = [f | ea | (r.FLAG_ND if k > last[i] else 0) for i, f in enumerate(self._fields)]
        self._last_read = [k] * r.BURST_WORDS
        self._burst_k = k
        return words

    def _read(self, addr: int, now: float) -> int:
        i = _OUTPUT_INDEX.get(addr)
        if i is not None:
            k = self._refresh(now)
            word = self._fields[i]
            if k > self._last_read[i]:
                word |= r.FLAG_ND
                self._last_read[i] = k
                self._burst_k = None
            return word | (r.FLAG_EA if self._diag else 0)
        if addr == r.PROD_ID:
            return r.PRODUCT_ID
        if addr == r.DIAG_STAT:
            self._refresh(now)
            word, self._diag = self._diag, 0
            return word
        if addr == r.MSC_CTRL and now >= self._self_test_end:
            self._finish_self_test()
        return self._regs.get(addr, 0)

    def _write(self, addr: int, byte: int, now: float) -> None:
        reg = addr & 0x7E
        high = addr & 1
        if reg in _READ_ONLY:
            return
        self._gen += 1
        if reg == r.GLOB_CMD:
            if not high:
                self._command(byte, now)
            return
        old = self._regs.get(reg, 0)
        value = (old & 0x00FF) | (byte << 8) if high else (old & 0xFF00) | byte
        self._regs[reg] = value
        if reg == r.SMPL_PRD:
            self._refresh(now)
            self._restart_sample_clock(now)
        elif reg == r.SENS_AVG:
            rng = _RANGE_BY_BITS.get((value >> 8) & 0x7)
            if rng is not None:
                self._gyro_lsb = r.GYRO_DPS_PER_LSB[rng]
            self._taps = 1 << (value & 0x7)
            self._requantize(now)
        elif reg == r.MSC_CTRL and high and value & r.MSC_CTRL_SELF_TEST:
            self._self_test_end = now + r.SELF_TEST_S
        elif reg in (r.XGYRO_OFF, r.YGYRO_OFF, r.ZGYRO_OFF):
            self._requantize(now)

    def _requantize(self, now: float) -> None:
        """Re-encode the present sample after a scale or offset change."""
        self._sync()
        if self._k_cached == self._sample_index(now) and not self._stuck:
            self._quantize()
        else:
            self._refresh(now)

    def _command(self, bits: int, now: float) -> None:
        if bits & r.GLOB_CMD_RESET:
            self._power_up(now, ready_after_s=r.RESET_S)
            return
        if bits & r.GLOB_CMD_FACTORY_RESTORE:
            for reg in (r.XGYRO_OFF, r.YGYRO_OFF, r.ZGYRO_OFF):
                self._regs[reg] = 0
        if bits & (r.GLOB_CMD_AUTONULL | r.GLOB_CMD_PRECISION_AUTONULL):
            self._refresh(now)
            for reg, rate_dps in zip(
                (r.XGYRO_OFF, r.YGYRO_OFF, r.ZGYRO_OFF), self._avg[0:3], strict=True
            ):
                q = round(-rate_dps / r.GYRO_OFF_DPS_PER_LSB)
                half = 1 << (r.GYRO_OFF_BITS - 1)
                self._regs[reg] = max(-half, min(half - 1, q)) & ((1 << r.GYRO_OFF_BITS) - 1)
        self._requantize(now)

    # --- frames -------------------------------------------------------------------------------

    def _transfer(self, values: Sequence[int], speed_hz: int, bits_per_word: int) -> list[int]:
        self._sync()
        now = self.clock.now_s()
        if now >= self._next_fault_t:
            self._run_faults(now)
        self.transfers += 1
        n = len(values)
        if not self._present or self.cshigh:
            return [0xFF] * n
        if now < self._ready_t:
            return [0x00] * n
        if now >= self._self_test_end:
            self._finish_self_test()
        bad = (
            self.mode != 3
            or self.lsbfirst
            or n % 2 == 1
            or (bits_per_word or self.bits_per_word) not in (8, 16)
            or speed_hz > (LOW_POWER_MAX_HZ if self._low_power() else NORMAL_MAX_HZ)
        )
        if bad:
            return self._corrupted(values)
        out: list[int] = []
        i = 0
        while i < n:
            cmd = (values[i] << 8) | values[i + 1]
            i += 2
            self.frames += 1
            prev = self._pending
            out.append(prev >> 8)
            out.append(prev & 0xFF)
            if cmd & 0x8000:
                self._write((cmd >> 8) & 0x7F, cmd & 0xFF, now)
                self._pending = 0
                if now < self._ready_t:  # a reset: the part stops answering at once
                    out.extend([0x00] * (n - i))
                    break
            elif (cmd >> 8) == (r.BURST_CMD >> 8):
                words = self._burst_words(now)
                count = min(r.BURST_WORDS, (n - i) // 2)
                if speed_hz > BURST_MAX_HZ:
                    self._diag |= _DIAG_SPI_FAIL
                    words = [self._flip_bits(w) for w in words]
                for w in words[:count]:
                    out.append(w >> 8)
                    out.append(w & 0xFF)
                i += 2 * count
                self.frames += count
                self._pending = 0
            else:
                self._pending = self._read((cmd >> 8) & 0x7E, now)
        return out

    def _corrupted(self, values: Sequence[int]) -> list[int]:
        """What a broken transfer reads: the pending word shifted by a clock edge, then noise.
        The part latches its SPI failure flag and executes none of the frames."""
        self._diag |= _DIAG_SPI_FAIL
        self.frames += len(values) // 2
        first = ((self._pending >> 1) | 0x8000) & 0xFFFF
        out = [first >> 8, first & 0xFF]
        out.extend(self._rng.getrandbits(8) for _ in range(len(values) - 2))
        self._pending = self._rng.getrandbits(16)
        return out[: len(values)]

    def _flip_bits(self, word: int) -> int:
        flips = 0
        for bit in range(16):
            if self._rng.random() < 0.05:
                flips |= 1 << bit
        return word ^ (flips or 1 << self._rng.randrange(16))

    # --- precomputed mode ---------------------------------------------------------------------

    def precompute(self, duration_s: float) -> int:
        """Ask the source now for every internal sample of the next `duration_s` (s of the
        clock) and serve bursts from them (module docstring); returns the samples kept."""
        with self._lock:
            self._sync()
            now = max(self.clock.now_s(), self._ready_t)
            window = self._window
            end = self._sample_index(now + duration_s)
            if window:
                first = window[0][0]
            else:
                first = max(self._k0, self._sample_index(now) - self._taps + 1)
            rows = [(v, ok) for _, v, ok in window]
            for j in range(first + len(rows), end + 1):
                rows.append(self._reading(self._t0 + (j - self._k0) * self._period_s))
            table = _Table(self, first, rows)
            self._table = table
            for nd in (True, False):  # made now rather than in the first reader's transfer
                table.words(self).burst(nd, bool(self._diag))
            # Streaming resumes after the table with the filter's history in place.
            keep = rows[-128:]
            self._window = deque((end - len(keep) + 1 + i, v, ok) for i, (v, ok) in enumerate(keep))
            return len(rows)

    def _encoding(self) -> tuple:
        """What turns samples into words: taps, gyro LSB, gyro offsets, supply override."""
        offsets = tuple(self._regs.get(a, 0) for a in (r.XGYRO_OFF, r.YGYRO_OFF, r.ZGYRO_OFF))
        return (self._taps, self._gyro_lsb, offsets, self._supply_override, self._k0)

    def _sync(self) -> None:
        """Bring the streaming state up to what the fast path served."""
        if self._lazy_row >= 0 and self._table is not None:
            self._load_row(self._table, self._lazy_row, latch=False)
        self._lazy_row = -1
        if self._burst_k is not None:
            self._last_read = [self._burst_k] * r.BURST_WORDS

    def _load_row(self, table: _Table, i: int, latch: bool) -> None:
        words = table.words(self)
        self._fields = words.fields[i].tolist()
        self._avg = tuple(words.avg[i].tolist())
        self._mag_ok = bool(table.mag_ok[i])
        if latch:
            self._diag |= words.diag[i] | self._alarm_bits

    def _serve_burst(self, table: _Table, speed_hz: int, bits_per_word: int) -> list[int] | None:
        """A burst from the table, or None when anything but a plain burst of a tabled sample
        is going on (then the streaming path answers, with every rule)."""
        now = self.clock.now_s()
        if (
            now >= self._next_fault_t
            or now >= self._self_test_end
            or now < self._ready_t
            or self._burst_k is None
            or self._pending
            or self._stuck
            or not self._present
            or self.cshigh
            or self.mode != 3
            or self.lsbfirst
            or speed_hz > BURST_MAX_HZ
            or (bits_per_word or self.bits_per_word) not in (8, 16)
            or (speed_hz > LOW_POWER_MAX_HZ and self._low_power())
        ):
            return None
        k = self._k0 + math.floor((now - self._t0) / self._period_s)
        if not table.serves(self, k):
            return None
        words = table.derived
        if words is None or words.gen != self._gen:
            return None
        i = k - table.j0
        if k != self._k_cached:
            self._k_cached = k
            self._lazy_row = i
            latched = words.diag[i] | self._alarm_bits
            if latched:
                self._diag |= latched
        nd = k > self._burst_k
        self._burst_k = k
        self.transfers += 1
        self.frames += 1 + r.BURST_WORDS
        at = i * _BURST_BYTES
        return list(words.burst(nd, bool(self._diag))[at : at + _BURST_BYTES])

    # --- inspection (tests, the demo) ---------------------------------------------------------

    @property
    def precomputed_until_s(self) -> float | None:
        """The clock time (s) of the last sample `precompute` made, None without a table."""
        return None if self._table is None else self._table.t_end_s

    @property
    def sample_period_s(self) -> float:
        """The internal sample period now set by SMPL_PRD (s)."""
        return self._period_s

    def register(self, addr: int) -> int:
        """A control register's value, without going through the bus."""
        return self._regs.get(addr & 0x7E, 0)


_BURST_BYTES = 2 + 2 * r.BURST_WORDS
_BURST_HI = r.BURST_CMD >> 8


class _Words:
    """The register words of a table's samples for one configuration (generation `gen`)."""

    def __init__(
        self, gen: int, key: tuple, fields: np.ndarray, avg: np.ndarray, diag: list[int]
    ) -> None:
        self.gen = gen
        self.key = key  # the configuration they are for (FakeSpiDev._encoding)
        self.fields = fields  # (M, 12) int64, no flags
        self.avg = avg  # (M, 11) the filtered values
        self.diag = diag  # DIAG_STAT bits each sample latches (supply, over range)
        self._bursts: dict[tuple[bool, bool], bytes] = {}

    def burst(self, nd: bool, ea: bool) -> bytes:
        """Every sample's burst answer (26 bytes each) with ND and EA as given."""
        out = self._bursts.get((nd, ea))
        if out is None:
            flags = (r.FLAG_ND if nd else 0) | (r.FLAG_EA if ea else 0)
            rows = np.zeros((len(self.fields), 1 + r.BURST_WORDS), dtype=">u2")
            rows[:, 1:] = self.fields | flags
            out = self._bursts[(nd, ea)] = rows.tobytes()
        return out


class _Table:
    """The source's samples j0.. on one sample clock (t0, k0, period), kept by precompute."""

    def __init__(self, dev: FakeSpiDev, j0: int, rows: list[tuple[tuple[float, ...], bool]]):
        self.j0 = j0
        self.t0_s, self.k0, self.period_s = dev._t0, dev._k0, dev._period_s
        self.values = np.array([v for v, _ in rows], dtype=np.float64).reshape(-1, 11)
        self.mag_ok = np.array([ok for _, ok in rows], dtype=bool)
        self.t_first_s = self.t0_s + (j0 - self.k0) * self.period_s
        self.t_end_s = self.t_first_s + (len(rows) - 1) * self.period_s
        self.derived: _Words | None = None

    def serves(self, dev: FakeSpiDev, k: int) -> bool:
        return (
            self.j0 <= k < self.j0 + len(self.values)
            and dev._period_s == self.period_s
            and dev._t0 == self.t0_s
            and dev._k0 == self.k0
        )

    def words(self, dev: FakeSpiDev) -> _Words:
        derived = self.derived
        if derived is None or derived.gen != dev._gen:
            key = dev._encoding()
            if derived is not None and derived.key == key:
                derived.gen = dev._gen  # rewritten with the values it had (configure)
            else:
                self.derived = derived = self._encode(dev, key)
        return derived

    def _encode(self, dev: FakeSpiDev, key: tuple) -> _Words:
        """What `_refresh` + `_quantize` give for every sample, in the same float operations
        in the same order (so the words are those of the streaming model, to the bit)."""
        v = self.values
        m = len(v)
        taps = dev._taps
        # The filter averages the 2^B latest samples, fewer just after the clock started.
        first = max(self.j0, dev._k0)
        count = np.minimum(taps, np.arange(self.j0, self.j0 + m) - first + 1).clip(1, None)
        total = np.zeros_like(v)
        for d in range(taps - 1, -1, -1):  # oldest first, as sum() adds them
            use = (count[d:] > d)[:, None]
            total[d:] += np.where(use, v[: m - d], 0.0)
        avg = np.where((count == 1)[:, None], v, total / count[:, None])
        regs = dev._regs
        supply = avg[:, 10] if dev._supply_override is None else np.full(m, dev._supply_override)
        diag = np.where(supply < 4.75, _DIAG_SUPPLY_LOW, 0)
        diag |= np.where(supply > 5.25, _DIAG_SUPPLY_HIGH, 0)
        fields = np.zeros((m, r.BURST_WORDS), dtype=np.int64)
        fields[:, 0] = np.clip(np.rint(supply / r.SUPPLY_V_PER_LSB), 0, 0x3FFF)
        off = r.GYRO_OFF_DPS_PER_LSB
        over = np.zeros(m, dtype=bool)
        for i in range(9):
            value = avg[:, i]
            if i < 3:
                reg = (r.XGYRO_OFF, r.YGYRO_OFF, r.ZGYRO_OFF)[i]
                value = value + _sext(regs.get(reg, 0), r.GYRO_OFF_BITS) * off
                scale = dev._gyro_lsb
            else:
                scale = r.ACCEL_G_PER_LSB if i < 6 else r.MAG_GAUSS_PER_LSB
            q = np.rint(value / scale)
            over |= (q > _SIGNED14_MAX) | (q < _SIGNED14_MIN)
            fields[:, 1 + i] = np.clip(q, _SIGNED14_MIN, _SIGNED14_MAX).astype(np.int64) & 0x3FFF
        fields[~self.mag_ok, 7:10] = 0
        t = np.rint((avg[:, 9] - r.TEMP_C_AT_ZERO) / r.TEMP_C_PER_LSB)
        fields[:, 10] = np.clip(t, _SIGNED12_MIN, _SIGNED12_MAX).astype(np.int64) & 0x0FFF
        diag |= np.where(over, _DIAG_OVER_RANGE, 0)
        return _Words(dev._gen, key, fields, avg, diag.tolist())
