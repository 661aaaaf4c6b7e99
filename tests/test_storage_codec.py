"""The stored form of a block: exact round trip, and every damaged byte is caught."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from gyrogate.storage.blockcodec import WORDS_PER_FRAME, decode_block, encode_block

frames = st.integers(1, 64)


@st.composite
def blocks(draw):
    n = draw(frames)
    words = draw(hnp.arrays(np.uint16, (n, WORDS_PER_FRAME)))
    t = draw(
        hnp.arrays(np.float64, (n,), elements=st.floats(-1e12, 1e12, allow_nan=False, width=64))
    )
    return words, t


@given(blocks())
def test_round_trip_is_bit_exact(block):
    words, t = block
    enc = encode_block(words, t)
    assert len(enc.words) == words.size * 2 and len(enc.t_s) == t.size * 8
    w2, t2 = decode_block(enc.words, enc.t_s, enc.n_frames, enc.crc32)
    assert w2.dtype == np.uint16 and w2.shape == words.shape
    assert np.array_equal(w2, words)
    assert t2.tobytes() == t.tobytes()  # bits, not just values (-0.0, subnormals)
    assert enc.t_first_s == t[0] and enc.t_last_s == t[-1]


@settings(max_examples=200)
@given(blocks(), st.data())
def test_any_flipped_bit_is_detected(block, data):
    enc = encode_block(*block)
    blob = bytearray(enc.words + enc.t_s)
    i = data.draw(st.integers(0, len(blob) - 1))
    blob[i] ^= 1 << data.draw(st.integers(0, 7))
    words, t = bytes(blob[: len(enc.words)]), bytes(blob[len(enc.words) :])
    with pytest.raises(ValueError, match="crc32"):
        decode_block(words, t, enc.n_frames, enc.crc32)


def test_little_endian_layout():
    words = np.array([[0x0102] + [0] * 11], dtype=np.uint16)
    enc = encode_block(words, np.array([1.0]))
    assert enc.words[:2] == b"\x02\x01"
    assert enc.t_s == np.array([1.0], dtype="<f8").tobytes()


def test_truncated_blobs_are_refused():
    enc = encode_block(np.zeros((40, 12), np.uint16), np.arange(40.0))
    with pytest.raises(ValueError, match="words blob"):
        decode_block(enc.words[:-2], enc.t_s, 40, enc.crc32)
    with pytest.raises(ValueError, match="time blob"):
        decode_block(enc.words, enc.t_s[:-8], 40, enc.crc32)


@pytest.mark.parametrize(
    ("words", "t", "error"),
    [
        (np.zeros((40, 12), np.int32), np.arange(40.0), TypeError),
        (np.zeros((40, 11), np.uint16), np.arange(40.0), ValueError),
        (np.zeros((40, 12), np.uint16), np.arange(39.0), ValueError),
        (np.zeros((0, 12), np.uint16), np.arange(0.0), ValueError),
        (np.zeros((2, 12), np.uint16), np.array([0.0, np.nan]), ValueError),
    ],
)
def test_malformed_blocks_are_refused(words, t, error):
    with pytest.raises(error):
        encode_block(words, t)
