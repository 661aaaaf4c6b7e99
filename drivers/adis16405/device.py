"""The ADIS16405 over any spidev-like transport (`xfer2(list[int], speed_hz, delay_usec)`).

Register access uses one transfer per 16-bit frame, so chip select rises between frames and
the datasheet's stall time passes as the transfer's `delay_usec`; a burst is one 26-byte
transfer with chip select held, as burst mode requires. Multi-frame sequences hold a lock so
that another thread's frame cannot slip into the one-frame read latency.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gyrogate.errors import GyrogateError
from gyrogate.log import get_logger

from . import bus as spibus
from . import codec
from . import registers as r
from .bus import SPI_MODE
from .mounting import Mounting

LOW_POWER_MAX_SPEED_HZ = 300_000
NORMAL_MAX_SPEED_HZ = 2_000_000
BURST_MAX_SPEED_HZ = 1_000_000
_BURST_TX = list(codec.BURST_FRAME)
_NOP_TX = [0x00, 0x00]  # reads FLASH_CNT: harmless, clocks out the pending answer

_log = get_logger(__name__)


class Adis16405Error(GyrogateError, RuntimeError):
    """The device did not do what was asked (configuration not taken, self-test stuck...)."""


class ProbeError(Adis16405Error):
    """No ADIS16405 answered on `bus`: `value` is what PROD_ID read."""

    def __init__(self, bus: str, value: int, message: str) -> None:
        super().__init__(message)
        self.bus = bus
        self.value = value


@dataclass(frozen=True, slots=True)
class Config:
    """What the device is set to (read back from it)."""

    smpl_prd: int
    sens_avg: int
    sample_rate_hz: float
    filter_taps: int
    gyro_range_dps: int


DEFAULT_CONFIG = Config(0x0001, 0x0402, 1.0 / codec.smpl_prd_period_s(0x0001), 4, 300)


@dataclass(frozen=True, slots=True)
class Frame:
    """One burst: raw words, values in the car's FRD axes, flags and the time of the transfer.

    `t_s` is the midpoint of the transfer on the driver's monotonic clock; `transfer_s` its
    duration. `mag_gauss` None: the magnetometer read exactly zero on all axes (lost).
    `valid` False: all-ones (nothing on the bus) or all-zeros (device starting up) words.
    """

    words: tuple[int, ...]
    t_s: float
    transfer_s: float
    gyro_dps: tuple[float, float, float]
    accel_g: tuple[float, float, float]
    mag_gauss: tuple[float, float, float] | None
    temp_c: float
    supply_v: float
    aux_v: float
    new_data: bool
    alarm: bool
    valid: bool


@dataclass(frozen=True, slots=True)
class SelfTestResult:
    passed: bool
    diag: codec.DiagStatus


@dataclass(slots=True)
class Stats:
    """Counters of what the reader has seen; bad frames are counted, never raised."""

    bursts: int = 0
    invalid: int = 0
    repeated: int = 0  # ND clear: no new internal sample since the previous burst
    alarms: int = 0


class Adis16405:
    """Driver of one ADIS16405 on an opened spidev-like object `spi`.

    Parameters:
    - `bus_name`: how errors name the bus (default: `/dev/spidev?.?` when unknown).
    - `speed_hz`: SCLK for register access, Hz (default 1 MHz; the part allows 2 MHz, and
      300 kHz in its low-power sample rates, which the driver switches to by itself).
    - `burst_speed_hz`: SCLK for burst reads, Hz (default 1 MHz, the part's burst maximum).
    - `stall_us`: pause after each register frame, us (default 10; datasheet 9, 75 low power).
    - `mounting`: signed sensor axes giving the car's forward, right, down (default aligned).
    - `monotonic`, `sleep`: the time source for timestamps and waits (default `time.*`).
    """

    def __init__(
        self,
        spi: Any,
        *,
        bus_name: str = "/dev/spidev?.?",
        speed_hz: int = 1_000_000,
        burst_speed_hz: int = BURST_MAX_SPEED_HZ,
        stall_us: int = 10,
        mounting: Sequence[str] | Mounting = ("+x", "+y", "+z"),
        monotonic: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not 0 < speed_hz <= NORMAL_MAX_SPEED_HZ:
            raise ValueError(f"speed_hz must be 1..{NORMAL_MAX_SPEED_HZ}, got {speed_hz}")
        if not 0 < burst_speed_hz <= BURST_MAX_SPEED_HZ:
            raise ValueError(
                f"burst_speed_hz must be 1..{BURST_MAX_SPEED_HZ}, got {burst_speed_hz}"
            )
        self.spi = spi
        self.bus_name = bus_name
        self.mounting = mounting if isinstance(mounting, Mounting) else Mounting.parse(mounting)
        self._speed_hz = int(speed_hz)
        self._burst_speed_hz = int(burst_speed_hz)
        self._stall_us = int(stall_us)
        self._monotonic = monotonic
        self._sleep = sleep
        self._lock = threading.Lock()
        self.stats = Stats()
        self.config = DEFAULT_CONFIG
        self.requested: tuple[float, int, int] | None = None  # the last configure() arguments
        self._wanted = (DEFAULT_CONFIG.smpl_prd, DEFAULT_CONFIG.sens_avg)
        # Set by an unreadable burst, cleared by ensure_configured(): the part may have been
        # power-cycled and lost its configuration while it was away.
        self.lost_contact = False
        self._outage_frames = 0
        if getattr(spi, "mode", SPI_MODE) != SPI_MODE:
            spi.mode = SPI_MODE

    @classmethod
    def open(
        cls, bus: int = 0, device: int = 0, speed_hz: int = 1_000_000, **kwargs: Any
    ) -> Adis16405:
        """Open `/dev/spidev<bus>.<device>` (needs the spidev module) and wrap it."""
        spi = spibus.open_spidev(bus, device, speed_hz)
        return cls(spi, bus_name=spibus.bus_name(bus, device), speed_hz=speed_hz, **kwargs)

    def close(self) -> None:
        self.spi.close()

    # --- register access ----------------------------------------------------------------------

    def _low_power(self) -> bool:
        return codec.smpl_prd_low_power(self.config.smpl_prd)

    def _frame(self, tx: list[int]) -> int:
        if self._low_power():
            speed, stall = min(self._speed_hz, LOW_POWER_MAX_SPEED_HZ), max(self._stall_us, 75)
        else:
            speed, stall = self._speed_hz, self._stall_us
        rx = self.spi.xfer2(tx, speed, stall)
        return int((rx[0] << 8) | rx[1])

    def read_registers(self, addrs: Sequence[int]) -> list[int]:
        """Read 16-bit registers, pipelined: each frame returns the previous frame's answer."""
        frames = [list(codec.read_frame(a)) for a in addrs] + [_NOP_TX]
        with self._lock:
            answers = [self._frame(tx) for tx in frames]
        return answers[1:]

    def read_register(self, addr: int) -> int:
        return self.read_registers((addr,))[0]

    def write_register(self, addr: int, value: int) -> None:
        """Write a 16-bit register as two byte writes: low address first, then high."""
        data = codec.write_frames(addr, value)
        with self._lock:
            self._frame(list(data[0:2]))
            self._frame(list(data[2:4]))

    def write_byte(self, addr: int, byte: int) -> None:
        with self._lock:
            self._frame(list(codec.write_byte_frame(addr, byte)))

    # --- identification and configuration -----------------------------------------------------

    def probe(self, timeout_s: float = 0.0) -> int:
        """Check PROD_ID reads 0x4015; returns it. Retries all-ones/all-zeros answers (a
        device still starting up) until `timeout_s` (s, default 0: one attempt), then raises
        ProbeError naming the bus and the value read."""
        deadline = self._monotonic() + timeout_s
        while True:
            value = self.read_register(r.PROD_ID)
            if value == r.PRODUCT_ID:
                return value
            if value not in (0x0000, 0xFFFF) or self._monotonic() >= deadline:
                raise ProbeError(self.bus_name, value, self._probe_message(value))
            self._sleep(0.01)

    def _probe_message(self, value: int) -> str:
        what = f"PROD_ID (0x{r.PROD_ID:02X}) read 0x{value:04X}"
        if value == 0xFFFF:
            return (
                f"no ADIS16405 on {self.bus_name}: {what}, all ones: nothing drives MISO "
                "(unplugged, unpowered, or the wrong chip select)"
            )
        if value == 0x0000:
            return (
                f"no ADIS16405 on {self.bus_name}: {what}, all zeros: the device is starting "
                "up or held in reset, or MISO is shorted low"
            )
        return (
            f"wrong device on {self.bus_name}: {what} ({value}), expected "
            f"0x{r.PRODUCT_ID:04X} ({r.PRODUCT_ID}, ADIS16405)"
        )

    def configure(
        self, sample_rate_hz: float = 819.2, filter_taps: int = 4, gyro_range_dps: int = 300
    ) -> Config:
        """Set the internal sample rate (Hz, nearest the part can do; 0.41..819.2), the number
        of filter taps (power of two 1..128) and the gyro range (75, 150 or 300 deg/s); read
        both registers back. Returns what the device now runs at."""
        smpl_prd = codec.smpl_prd_for_rate(sample_rate_hz)
        sens_avg = codec.sens_avg_word(gyro_range_dps, filter_taps)
        self.requested = (sample_rate_hz, filter_taps, gyro_range_dps)
        self._wanted = (smpl_prd, sens_avg)
        # The part needs the low-power clock as soon as the low byte of a slow SMPL_PRD lands,
        # and until a fast one is complete: write it at the slower of the two speeds.
        if codec.smpl_prd_low_power(smpl_prd):
            self._set_config(smpl_prd, self.config.sens_avg)
        self.write_register(r.SMPL_PRD, smpl_prd)
        self._set_config(smpl_prd, self.config.sens_avg)
        self.write_register(r.SENS_AVG, sens_avg)
        got_prd, got_avg = self.read_registers((r.SMPL_PRD, r.SENS_AVG))
        if (got_prd, got_avg) != (smpl_prd, sens_avg):
            raise Adis16405Error(
                f"configuration did not take on {self.bus_name}: wrote SMPL_PRD 0x{smpl_prd:04X}"
                f" SENS_AVG 0x{sens_avg:04X}, read back 0x{got_prd:04X} 0x{got_avg:04X}"
            )
        self._set_config(smpl_prd, sens_avg)
        return self.config

    def _set_config(self, smpl_prd: int, sens_avg: int) -> None:
        rng, taps = codec.parse_sens_avg(sens_avg)
        rate = 1.0 / codec.smpl_prd_period_s(smpl_prd)
        self.config = Config(smpl_prd, sens_avg, rate, taps, rng)

    def ensure_configured(self) -> bool:
        """Re-apply the last `configure` if the device lost it (a replug or reset restores the
        defaults). Returns True when it had to. Raises ProbeError if no device answers."""
        self.probe()
        self.lost_contact = False
        got_prd, got_avg = self.read_registers((r.SMPL_PRD, r.SENS_AVG))
        if self.requested is None:
            if _parsable(got_avg):
                self._set_config(got_prd, got_avg)
            return False
        want = self._wanted
        if (got_prd, got_avg) == want:
            self._set_config(got_prd, got_avg)
            return False
        _log.info(
            "adis16405 lost its configuration, re-applying",
            bus=self.bus_name,
            smpl_prd=f"0x{got_prd:04X}",
            sens_avg=f"0x{got_avg:04X}",
        )
        self.configure(*self.requested)
        return True

    # --- data ---------------------------------------------------------------------------------

    def read_burst_words(self) -> list[int]:
        """The 12 raw burst words (SUPPLY, gyro xyz, accel xyz, mag xyz, TEMP, AUX_ADC) in
        sensor axes, flags included: the cheapest read, for an acquisition loop."""
        with self._lock:
            rx = self.spi.xfer2(_BURST_TX, self._burst_hz, 0)
        return [(rx[i] << 8) | rx[i + 1] for i in range(2, 26, 2)]

    @property
    def config(self) -> Config:
        return self._config

    @config.setter
    def config(self, config: Config) -> None:
        self._config = config
        # The burst clock follows the sample rate (300 kHz in the low-power rates); kept
        # with the configuration so that a burst does not work it out again.
        if codec.smpl_prd_low_power(config.smpl_prd):
            self._burst_hz = min(self._burst_speed_hz, LOW_POWER_MAX_SPEED_HZ)
        else:
            self._burst_hz = self._burst_speed_hz

    def raw_burst_reader(self) -> Callable[[bytearray, int], float]:
        """The acquisition loop's read: `read(raw, row)` does one burst transfer, copies its
        26 received bytes (the command frame's answer, then the 12 words, big-endian) to
        `raw[26 * row:][:26]` and returns the transfer's midpoint time on the driver's clock
        (s), as `read_burst_into` does. The words are cut out per block by
        `codec.burst_words_from_bytes`, so a poll costs one transfer and one copy."""
        xfer = self.spi.xfer2
        mono = self._monotonic
        lock = self._lock
        tx = _BURST_TX
        size = codec.BURST_BYTES

        def read(raw: bytearray, row: int) -> float:
            t0 = mono()
            with lock:
                rx = xfer(tx, self._burst_hz, 0)
            t1 = mono()
            at = row * size
            raw[at : at + size] = rx  # spidev answers as many bytes as it was given
            return 0.5 * (t0 + t1)

        return read

    def read_burst_into(self, block: np.ndarray, row: int) -> float:
        """Read one burst into `block[row, :12]` (a preallocated (N, 12) integer array) and
        return the transfer's midpoint time on the driver's monotonic clock (s)."""
        t0 = self._monotonic()
        words = self.read_burst_words()
        t1 = self._monotonic()
        block[row, :12] = words
        return 0.5 * (t0 + t1)

    def burst_read(self) -> Frame:
        """One burst decoded into the car's axes. Unreadable frames come back with `valid`
        False, are counted and logged once per outage, and set `lost_contact`: call
        `ensure_configured()` once bursts are readable again."""
        t0 = self._monotonic()
        words = self.read_burst_words()
        t1 = self._monotonic()
        v = codec.decode_burst(words, self.config.gyro_range_dps)
        st = self.stats
        st.bursts += 1
        if not v.valid:
            st.invalid += 1
            self._outage_frames += 1
            if not self.lost_contact:
                self.lost_contact = True
                _log.warning(
                    "adis16405 burst unreadable",
                    bus=self.bus_name,
                    first_word=f"0x{words[0]:04X}",
                    meaning="all ones: no device" if words[0] == 0xFFFF else "all zeros",
                )
        else:
            if self._outage_frames:
                _log.info(
                    "adis16405 burst readable again",
                    bus=self.bus_name,
                    unreadable_frames=self._outage_frames,
                )
                self._outage_frames = 0
            if not v.new_data:
                st.repeated += 1
        if v.alarm:
            st.alarms += 1
        m = self.mounting
        return Frame(
            words=tuple(words),
            t_s=0.5 * (t0 + t1),
            transfer_s=t1 - t0,
            gyro_dps=m.apply(v.gyro_dps),
            accel_g=m.apply(v.accel_g),
            mag_gauss=None if v.mag_gauss is None else m.apply(v.mag_gauss),
            temp_c=v.temp_c,
            supply_v=v.supply_v,
            aux_v=v.aux_v,
            new_data=v.new_data,
            alarm=v.alarm,
            valid=v.valid,
        )

    def decode_block(self, words: np.ndarray) -> codec.BurstBlock:
        """Decode an (N, 12) block of burst words with this device's range, in the car's axes."""
        m = self.mounting
        return codec.decode_burst_block(words, self.config.gyro_range_dps, m.permutation, m.signs)

    # --- diagnostics and commands -------------------------------------------------------------

    def read_diag(self) -> codec.DiagStatus:
        """DIAG_STAT (reading it clears the latched flags, and EA with them)."""
        return codec.decode_diag(self.read_register(r.DIAG_STAT))

    def self_test(self, timeout_s: float = 0.2) -> SelfTestResult:
        """Run the internal self-test (MSC_CTRL bit 10, ~35 ms) and report DIAG_STAT.

        `timeout_s` (s, default 0.2): how long bit 10 may stay set before giving up."""
        self.read_diag()  # drop flags latched before the test
        msc = self.read_register(r.MSC_CTRL)
        self.write_register(r.MSC_CTRL, (msc | r.MSC_CTRL_SELF_TEST) & 0xFFFF)
        self._sleep(r.SELF_TEST_S)
        deadline = self._monotonic() + timeout_s
        while self.read_register(r.MSC_CTRL) & r.MSC_CTRL_SELF_TEST:
            if self._monotonic() >= deadline:
                raise Adis16405Error(
                    f"self-test on {self.bus_name} did not finish: MSC_CTRL bit 10 still set "
                    f"after {r.SELF_TEST_S + timeout_s:.3f} s"
                )
            self._sleep(0.005)
        diag = self.read_diag()
        return SelfTestResult(passed=not diag.self_test_failed, diag=diag)

    def reset(self) -> None:
        """Software reset (GLOB_CMD bit 7): the device returns to its defaults; waits the
        datasheet's recovery time and checks PROD_ID. `ensure_configured` re-applies the last
        configuration."""
        self.write_byte(r.GLOB_CMD, r.GLOB_CMD_RESET)
        self.config = DEFAULT_CONFIG
        self._sleep(r.RESET_S)
        self.probe(timeout_s=0.1)

    def autonull(self, settle_s: float = 0.05) -> tuple[float, float, float]:
        """Zero the present gyro bias (GLOB_CMD bit 0; hold the car still). Waits `settle_s`
        (s) and returns the X/Y/ZGYRO_OFF corrections now applied, deg/s in sensor axes."""
        self.write_byte(r.GLOB_CMD, r.GLOB_CMD_AUTONULL)
        self._sleep(settle_s)
        return self.gyro_offsets_dps()

    def gyro_offsets_dps(self) -> tuple[float, float, float]:
        """X/Y/ZGYRO_OFF in deg/s (sensor axes)."""
        words = self.read_registers((r.XGYRO_OFF, r.YGYRO_OFF, r.ZGYRO_OFF))
        x, y, z = (codec.sign_extend(w, r.GYRO_OFF_BITS) * r.GYRO_OFF_DPS_PER_LSB for w in words)
        return (x, y, z)


def _parsable(sens_avg: int) -> bool:
    try:
        codec.parse_sens_avg(sens_avg)
    except ValueError:
        return False
    return True
