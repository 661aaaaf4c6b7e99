"""The stored form of a block: pure functions between arrays and bytes, no I/O.

A block is N frames of the ADIS16405 burst read (12 raw 16-bit words each, the order of the
burst: SUPPLY_OUT, XGYRO_OUT ... AUX_ADC) and one timestamp per frame (UTC Unix seconds,
mapped from the monotonic clock). Words are stored as N x 12 little-endian uint16 and times as
N little-endian float64, so a replay sees exactly the bits the live run saw. The checksum is
CRC-32 (zlib) over the word bytes followed by the time bytes.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from gyrogate.drivers.adis16405.registers import BURST_WORDS

WORDS_PER_FRAME = BURST_WORDS  # 12
MAX_FRAMES = 8192
_WORD = np.dtype("<u2")
_TIME = np.dtype("<f8")


@dataclass(frozen=True, slots=True)
class EncodedBlock:
    words: bytes
    t_s: bytes
    crc32: int
    n_frames: int
    t_first_s: float
    t_last_s: float


def block_crc32(words: bytes, t_s: bytes) -> int:
    return zlib.crc32(t_s, zlib.crc32(words)) & 0xFFFFFFFF


def encode_block(words: np.ndarray, t_s: np.ndarray) -> EncodedBlock:
    """Check and pack one block.

    words: (N, 12) uint16, raw burst words as read (other dtypes are refused rather than
        silently truncated). t_s: (N,) finite times in seconds (cast to float64).
    """
    words = np.asarray(words)
    t_s = np.asarray(t_s)
    if words.dtype != np.uint16:
        raise TypeError(f"words must be uint16, got {words.dtype}")
    if words.ndim != 2 or words.shape[1] != WORDS_PER_FRAME:
        raise ValueError(f"words must have shape (N, {WORDS_PER_FRAME}), got {words.shape}")
    n = words.shape[0]
    if not 1 <= n <= MAX_FRAMES:
        raise ValueError(f"a block holds 1..{MAX_FRAMES} frames, got {n}")
    if t_s.shape != (n,):
        raise ValueError(f"t_s must have shape ({n},), got {t_s.shape}")
    t64 = t_s.astype(_TIME, copy=False)
    if not np.all(np.isfinite(t64)):
        raise ValueError("t_s holds non-finite times")
    wb = np.ascontiguousarray(words, dtype=_WORD).tobytes()
    tb = np.ascontiguousarray(t64).tobytes()
    return EncodedBlock(wb, tb, block_crc32(wb, tb), n, float(t64[0]), float(t64[-1]))


def decode_block(
    words: bytes, t_s: bytes, n_frames: int, crc32: int
) -> tuple[np.ndarray, np.ndarray]:
    """Unpack a stored block; ValueError (with the reason) when it does not check out."""
    if len(words) != n_frames * WORDS_PER_FRAME * _WORD.itemsize:
        raise ValueError(f"words blob is {len(words)} bytes for {n_frames} frames")
    if len(t_s) != n_frames * _TIME.itemsize:
        raise ValueError(f"time blob is {len(t_s)} bytes for {n_frames} frames")
    actual = block_crc32(words, t_s)
    if actual != crc32:
        raise ValueError(f"crc32 {actual:08x} != stored {crc32 & 0xFFFFFFFF:08x}")
    w = np.frombuffer(words, dtype=_WORD).reshape(n_frames, WORDS_PER_FRAME).astype(np.uint16)
    t = np.frombuffer(t_s, dtype=_TIME).astype(np.float64)
    return w, t
