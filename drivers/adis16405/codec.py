"""ADIS16405 SPI frames and register words: pure functions, no I/O.

Frames are 16 bits, MSB first. A read sends `[0|A6..A0][xx]` and the answer comes back in the
*next* frame; a write sends `[1|A6..A0][D7..D0]`, one byte per frame (a 16-bit register is the
low-address byte then the high-address byte). Output words carry ND (bit 15) and EA (bit 14)
above their data bits.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from . import registers as r

# Bit masks of the data fields below the flags.
MASK14 = 0x3FFF
MASK12 = 0x0FFF
ALL_ONES = 0xFFFF

# Column indices in a burst (SUPPLY, XGYRO .. ZGYRO, XACCL .. ZACCL, XMAGN .. ZMAGN, TEMP, AUX).
COL_SUPPLY = 0
COLS_GYRO = slice(1, 4)
COLS_ACCEL = slice(4, 7)
COLS_MAG = slice(7, 10)
COL_TEMP = 10
COL_AUX = 11


# --- frames ------------------------------------------------------------------------------------


def _check_addr(addr: int) -> None:
    if not 0 <= addr <= 0x7F:
        raise ValueError(f"register address must be 0x00..0x7F, got {addr:#x}")


def read_frame(addr: int) -> bytes:
    """The 2 bytes that ask for register `addr`; its value arrives during the next frame."""
    _check_addr(addr)
    return bytes((addr, 0x00))


def write_byte_frame(addr: int, byte: int) -> bytes:
    """The 2 bytes writing one byte `byte` (0..255) to address `addr`."""
    _check_addr(addr)
    if not 0 <= byte <= 0xFF:
        raise ValueError(f"a write carries one byte, got {byte:#x}")
    return bytes((0x80 | addr, byte))


def write_frames(addr: int, value: int) -> bytes:
    """The 4 bytes (two frames) writing 16-bit `value` to the register at even address `addr`:
    the low byte to `addr`, then the high byte to `addr + 1`."""
    if addr & 1:
        raise ValueError(f"16-bit registers sit at even addresses, got {addr:#x}")
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"register value must be 0..0xFFFF, got {value:#x}")
    return write_byte_frame(addr, value & 0xFF) + write_byte_frame(addr + 1, value >> 8)


BURST_FRAME = bytes((r.BURST_CMD >> 8, r.BURST_CMD & 0xFF)) + bytes(2 * r.BURST_WORDS)
BURST_BYTES = len(BURST_FRAME)  # 26: the command frame, then 12 words


def burst_frame() -> bytes:
    """The 26 bytes of one burst read: the command `0x3E00`, then 12 words of clocks."""
    return BURST_FRAME


def words_from_bytes(data: Sequence[int]) -> list[int]:
    """Big-endian 16-bit words from an even number of bytes."""
    if len(data) % 2:
        raise ValueError(f"an even number of bytes is needed, got {len(data)}")
    return [(data[i] << 8) | data[i + 1] for i in range(0, len(data), 2)]


def burst_words_from_bytes(raw: bytes | bytearray | np.ndarray) -> np.ndarray:
    """(N, 12) uint16 burst words from N bursts' received bytes laid end to end (26 each:
    the command frame's answer, dropped, then the 12 words big-endian): the block form of
    `words_from_bytes(rx)[1:]`."""
    data = np.frombuffer(raw, dtype=">u2")
    if len(data) % (1 + r.BURST_WORDS):
        raise ValueError(f"bursts are {BURST_BYTES} bytes each, got {2 * len(data)} bytes")
    return data.reshape(-1, 1 + r.BURST_WORDS)[:, 1:].astype(np.uint16)


def words_to_bytes(words: Iterable[int]) -> bytes:
    """Big-endian bytes of 16-bit words."""
    out = bytearray()
    for w in words:
        out.append((w >> 8) & 0xFF)
        out.append(w & 0xFF)
    return bytes(out)


# --- words -------------------------------------------------------------------------------------


def sign_extend(word: int, bits: int) -> int:
    """The two's complement value of the low `bits` bits of `word` (flags above are ignored)."""
    half = 1 << (bits - 1)
    return ((word & ((1 << bits) - 1)) ^ half) - half


def encode_signed(value: int, bits: int) -> int:
    """The `bits`-wide two's complement field of `value` (no flags); `value` must fit."""
    half = 1 << (bits - 1)
    if not -half <= value < half:
        raise ValueError(f"{value} does not fit in {bits}-bit two's complement")
    return value & ((1 << bits) - 1)


def decode_signed14(word: int) -> int:
    """Gyro, accelerometer and magnetometer outputs: 14-bit two's complement."""
    return ((word & MASK14) ^ 0x2000) - 0x2000


def decode_signed12(word: int) -> int:
    """TEMP_OUT: 12-bit two's complement."""
    return ((word & MASK12) ^ 0x0800) - 0x0800


def decode_unsigned(word: int, bits: int) -> int:
    """SUPPLY_OUT (14 bits) and AUX_ADC (12 bits): unsigned."""
    return word & ((1 << bits) - 1)


def new_data(word: int) -> bool:
    """ND: a new internal sample since this register was last read."""
    return bool(word & r.FLAG_ND)


def alarm(word: int) -> bool:
    """EA: some DIAG_STAT flag is set."""
    return bool(word & r.FLAG_EA)


def gyro_scale_dps(gyro_range_dps: int) -> float:
    """deg/s per LSB for a gyro range of 75, 150 or 300 deg/s."""
    try:
        return r.GYRO_DPS_PER_LSB[gyro_range_dps]
    except KeyError:
        raise ValueError(
            f"gyro range must be one of {sorted(r.GYRO_DPS_PER_LSB)} deg/s, got {gyro_range_dps}"
        ) from None


def sens_avg_word(gyro_range_dps: int, filter_taps: int) -> int:
    """SENS_AVG for a range (75/150/300 deg/s) and a power-of-two number of filter taps (1..128).

    The datasheet requires at least 4 taps at +-150 deg/s and 16 at +-75 deg/s (the lower
    ranges are made by filtering)."""
    gyro_scale_dps(gyro_range_dps)
    if filter_taps < 1 or filter_taps & (filter_taps - 1) or filter_taps > 128:
        raise ValueError(f"filter taps must be a power of two 1..128, got {filter_taps}")
    b = filter_taps.bit_length() - 1
    min_b = {300: 0, 150: 2, 75: 4}[gyro_range_dps]
    if b < min_b:
        raise ValueError(
            f"+-{gyro_range_dps} deg/s needs at least {1 << min_b} filter taps, got {filter_taps}"
        )
    return (r.SENS_AVG_RANGE_BITS[gyro_range_dps] << 8) | b


def parse_sens_avg(word: int) -> tuple[int, int]:
    """(gyro range in deg/s, filter taps) from a SENS_AVG word; unknown range bits -> ValueError."""
    bits = (word >> 8) & 0x7
    for rng, code in r.SENS_AVG_RANGE_BITS.items():
        if code == bits:
            return rng, 1 << (word & 0x7)
    raise ValueError(f"SENS_AVG {word:#06x} has no valid range in bits 10:8")


def smpl_prd_period_s(word: int) -> float:
    """Internal sample period for a SMPL_PRD word: base (bit 7) x (N + 1)."""
    base = r.SMPL_PRD_BASE_SLOW_S if word & 0x80 else r.SMPL_PRD_BASE_FAST_S
    return base * ((word & 0x7F) + 1)


def smpl_prd_for_rate(sample_rate_hz: float) -> int:
    """The SMPL_PRD word whose rate is nearest `sample_rate_hz` (relative error), preferring the
    fast time base; N >= 1 on the fast base (819.2 Hz is the part's top rate)."""
    if not sample_rate_hz > 0:
        raise ValueError(f"sample rate must be positive, got {sample_rate_hz}")
    best_word, best_err = -1, float("inf")
    for word in [n for n in range(1, 128)] + [0x80 | n for n in range(128)]:
        rate = 1.0 / smpl_prd_period_s(word)
        err = abs(rate - sample_rate_hz) / sample_rate_hz
        if err < best_err - 1e-12:
            best_word, best_err = word, err
    if best_err > 0.05:
        lo = 1.0 / smpl_prd_period_s(0xFF)
        raise ValueError(
            f"sample rate {sample_rate_hz} Hz is outside {lo:.3f}..{r.MAX_SAMPLE_RATE_HZ} Hz"
        )
    return best_word


def smpl_prd_low_power(word: int) -> bool:
    """Whether SCLK must stay <= 300 kHz (slow time base or divisor N >= 0x0A)."""
    return bool(word & 0x80) or (word & 0x7F) >= 0x0A


# --- DIAG_STAT ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DiagStatus:
    """A decoded DIAG_STAT word (the register clears on read, so this is what was latched)."""

    word: int

    @property
    def ok(self) -> bool:
        return self.word == 0

    @property
    def flags(self) -> tuple[str, ...]:
        """Names of the flags set, lowest bit first."""
        return tuple(name for bit, name in r.DIAG_BITS.items() if self.word >> bit & 1)

    @property
    def self_test_failed(self) -> bool:
        return bool(self.word & (1 << 5 | 0xFC00))

    @property
    def spi_failure(self) -> bool:
        return bool(self.word & 1 << 3)

    @property
    def over_range(self) -> bool:
        return bool(self.word & 1 << 4)

    @property
    def supply_out_of_range(self) -> bool:
        return bool(self.word & 0b11)

    def __str__(self) -> str:
        return "ok" if self.ok else ", ".join(self.flags)


def decode_diag(word: int) -> DiagStatus:
    return DiagStatus(word & 0xFFFF)


# --- burst -------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BurstValues:
    """One burst decoded to physical units, in the sensor's own axes."""

    supply_v: float
    gyro_dps: tuple[float, float, float]
    accel_g: tuple[float, float, float]
    mag_gauss: tuple[float, float, float] | None  # None: all three read exactly zero (lost)
    temp_c: float
    aux_v: float
    new_data: bool  # ND of XGYRO_OUT (a burst refreshes all registers together)
    alarm: bool  # EA on any word
    valid: bool  # False for all-ones (nothing on the bus) or all-zeros (starting up) frames


def burst_valid(words: Sequence[int]) -> bool:
    """False for a burst of all-ones (nothing drives MISO) or all-zeros (device not ready)."""
    first = words[0]
    return not ((first == ALL_ONES or first == 0) and all(w == first for w in words))


def decode_burst(words: Sequence[int], gyro_range_dps: int = 300) -> BurstValues:
    """Decode the 12 burst words (sensor axes) with the gyro scale of `gyro_range_dps`."""
    if len(words) != r.BURST_WORDS:
        raise ValueError(f"a burst has {r.BURST_WORDS} words, got {len(words)}")
    gs = gyro_scale_dps(gyro_range_dps)
    a = r.ACCEL_G_PER_LSB
    m = r.MAG_GAUSS_PER_LSB
    s = [((w & MASK14) ^ 0x2000) - 0x2000 for w in words[1:10]]
    mag = None if s[6] == s[7] == s[8] == 0 else (s[6] * m, s[7] * m, s[8] * m)
    ea = 0
    for w in words:
        ea |= w
    return BurstValues(
        supply_v=(words[0] & MASK14) * r.SUPPLY_V_PER_LSB,
        gyro_dps=(s[0] * gs, s[1] * gs, s[2] * gs),
        accel_g=(s[3] * a, s[4] * a, s[5] * a),
        mag_gauss=mag,
        temp_c=r.TEMP_C_AT_ZERO + decode_signed12(words[10]) * r.TEMP_C_PER_LSB,
        aux_v=(words[11] & MASK12) * r.AUX_ADC_V_PER_LSB,
        new_data=bool(words[1] & r.FLAG_ND),
        alarm=bool(ea & r.FLAG_EA),
        valid=burst_valid(words),
    )


@dataclass(slots=True)
class BurstBlock:
    """N bursts decoded at once. Shapes: (N,) or (N, 3); float64 values, bool flags.

    Vectors are in the axes given by the mounting passed to `decode_burst_block` (sensor axes
    when none). `mag_gauss` rows are NaN where all three words read exactly zero (lost)."""

    supply_v: np.ndarray
    gyro_dps: np.ndarray
    accel_g: np.ndarray
    mag_gauss: np.ndarray
    temp_c: np.ndarray
    aux_v: np.ndarray
    new_data: np.ndarray
    alarm: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return len(self.supply_v)


@functools.lru_cache(maxsize=16)
def _vector_columns(
    gyro_range_dps: int,
    permutation: tuple[int, ...] | None,
    signs: tuple[float, ...] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """For the nine vector words (gyro, accelerometer, magnetometer; sensor axes): which one
    each output column takes, and its scale (units per LSB, times the mounting's sign).
    Made once per configuration: a block is decoded with one gather and one multiply, which
    gives the same bits as scaling first and mapping the axes after (a sign of +-1 is exact).
    """
    scale = np.repeat(
        np.array([gyro_scale_dps(gyro_range_dps), r.ACCEL_G_PER_LSB, r.MAG_GAUSS_PER_LSB]), 3
    )
    idx = np.arange(9, dtype=np.intp)
    if permutation is not None:
        perm = np.asarray(permutation, dtype=np.intp)
        sg = np.asarray(signs if signs is not None else (1.0, 1.0, 1.0), dtype=np.float64)
        idx = np.concatenate([perm, perm + 3, perm + 6])
        scale = scale[idx] * np.tile(sg, 3)
    idx.setflags(write=False)  # shared by every call with this configuration
    scale.setflags(write=False)
    return idx, scale


def _burst_words(words: np.ndarray) -> np.ndarray:
    w = np.asarray(words)
    if w.ndim != 2 or w.shape[1] != r.BURST_WORDS:
        raise ValueError(f"burst words must have shape (N, {r.BURST_WORDS}), got {w.shape}")
    out: np.ndarray = w.astype(np.int32, copy=False) & 0xFFFF
    return out


def _vectors(
    w: np.ndarray,
    gyro_range_dps: int,
    permutation: Sequence[int] | None,
    signs: Sequence[float] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 9) gyro, accelerometer and magnetometer columns in the mapped axes, and which
    frames are readable, of the int32 words `w`."""
    s = ((w[:, 1:10] & MASK14) ^ 0x2000) - 0x2000
    idx, scale = _vector_columns(
        gyro_range_dps,
        None if permutation is None else tuple(permutation),
        None if signs is None else tuple(signs),
    )
    vec: np.ndarray = s[:, idx] * scale
    # A lost magnetometer reads zero on all three axes, whichever way the axes are mapped.
    mag_lost = ~s[:, 6:9].any(axis=1)
    vec[mag_lost, 6:9] = np.nan
    first = w[:, :1]
    uniform = (w == first).all(axis=1)
    valid: np.ndarray = ~(uniform & ((first[:, 0] == ALL_ONES) | (first[:, 0] == 0)))
    return vec, valid


def decode_burst_vectors(
    words: np.ndarray,
    gyro_range_dps: int = 300,
    permutation: Sequence[int] | None = None,
    signs: Sequence[float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What the estimators and the driving events take of `decode_burst_block` (gyro_dps,
    accel_g, mag_gauss, valid), the same bits, without the supply, temperature, aux and
    flag columns nobody reads per block."""
    vec, valid = _vectors(_burst_words(words), gyro_range_dps, permutation, signs)
    return vec[:, 0:3], vec[:, 3:6], vec[:, 6:9], valid


def decode_burst_block(
    words: np.ndarray,
    gyro_range_dps: int = 300,
    permutation: Sequence[int] | None = None,
    signs: Sequence[float] | None = None,
) -> BurstBlock:
    """Decode an (N, 12) array of burst words.

    `permutation`/`signs` map sensor axes to output axes: `out[:, i] = signs[i] *
    sensor[:, permutation[i]]` for gyro, accelerometer and magnetometer alike (see
    `mounting.Mounting`); None keeps the sensor's axes.
    """
    w = _burst_words(words)
    vec, valid = _vectors(w, gyro_range_dps, permutation, signs)
    temp = ((w[:, COL_TEMP] & MASK12) ^ 0x0800) - 0x0800
    return BurstBlock(
        supply_v=(w[:, COL_SUPPLY] & MASK14) * r.SUPPLY_V_PER_LSB,
        gyro_dps=vec[:, 0:3],
        accel_g=vec[:, 3:6],
        mag_gauss=vec[:, 6:9],
        temp_c=r.TEMP_C_AT_ZERO + temp * r.TEMP_C_PER_LSB,
        aux_v=(w[:, COL_AUX] & MASK12) * r.AUX_ADC_V_PER_LSB,
        new_data=(w[:, 1] & r.FLAG_ND) != 0,
        alarm=np.asarray((w & r.FLAG_EA).any(axis=1)),
        valid=valid,
    )
