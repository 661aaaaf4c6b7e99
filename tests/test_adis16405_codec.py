"""ADIS16405 codecs: frames, word decoding, DIAG_STAT, the vectorized burst decode, mounting."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from gyrogate.drivers.adis16405 import codec
from gyrogate.drivers.adis16405 import registers as r
from gyrogate.drivers.adis16405.mounting import Mounting

WORD = st.integers(0, 0xFFFF)
FLAGS = st.sampled_from([0, r.FLAG_ND, r.FLAG_EA, r.FLAG_ND | r.FLAG_EA])

# --- frames ------------------------------------------------------------------------------------


def test_read_frame_is_address_then_zero():
    assert codec.read_frame(r.PROD_ID) == b"\x56\x00"
    assert codec.read_frame(r.XGYRO_OUT) == b"\x04\x00"
    assert codec.read_frame(r.DIAG_STAT) == b"\x3c\x00"


def test_write_frames_low_address_then_high_address():
    # The datasheet's own example: SENS_AVG = 0x0402 -> 0xB802, 0xB904.
    assert codec.write_frames(r.SENS_AVG, 0x0402) == bytes([0xB8, 0x02, 0xB9, 0x04])
    assert codec.write_frames(r.SMPL_PRD, 0x000F) == bytes([0xB6, 0x0F, 0xB7, 0x00])


def test_reset_and_burst_frames():
    assert codec.write_byte_frame(r.GLOB_CMD, r.GLOB_CMD_RESET) == b"\xbe\x80"
    burst = codec.burst_frame()
    assert burst[:2] == b"\x3e\x00"
    assert len(burst) == 2 + 2 * 12
    assert set(burst[2:]) == {0}


def test_frames_reject_bad_arguments():
    with pytest.raises(ValueError):
        codec.read_frame(0x80)
    with pytest.raises(ValueError):
        codec.write_frames(0x37, 1)  # odd address
    with pytest.raises(ValueError):
        codec.write_byte_frame(0x38, 0x100)
    with pytest.raises(ValueError):
        codec.words_from_bytes([1, 2, 3])


@given(st.lists(WORD, max_size=20))
def test_words_bytes_round_trip(words):
    data = codec.words_to_bytes(words)
    assert len(data) == 2 * len(words)
    assert codec.words_from_bytes(list(data)) == words


@given(st.integers(0, 0x7E).map(lambda a: a & 0x7E), st.integers(0, 0xFFFF))
def test_write_frames_carry_the_value_bytes(addr, value):
    f = codec.write_frames(addr, value)
    assert f[0] == 0x80 | addr and f[2] == 0x80 | (addr + 1)
    assert f[1] | (f[3] << 8) == value


# --- words -------------------------------------------------------------------------------------


@given(
    st.integers(2, 16).flatmap(
        lambda b: st.tuples(st.just(b), st.integers(-(1 << (b - 1)), (1 << (b - 1)) - 1))
    )
)
def test_signed_round_trip_every_width(bits_value):
    bits, value = bits_value
    field = codec.encode_signed(value, bits)
    assert 0 <= field < 1 << bits
    assert codec.sign_extend(field, bits) == value


@given(st.integers(-(1 << 13), (1 << 13) - 1), FLAGS)
def test_signed14_flags_never_leak(value, flags):
    word = codec.encode_signed(value, 14) | flags
    assert codec.decode_signed14(word) == value
    assert codec.new_data(word) == bool(flags & 0x8000)
    assert codec.alarm(word) == bool(flags & 0x4000)


@given(st.integers(-(1 << 11), (1 << 11) - 1), FLAGS, st.integers(0, 3))
def test_signed12_flags_and_unused_bits_never_leak(value, flags, unused):
    word = codec.encode_signed(value, 12) | flags | unused << 12
    assert codec.decode_signed12(word) == value


@given(st.integers(0, 0x3FFF), FLAGS)
def test_unsigned14_flags_never_leak(value, flags):
    assert codec.decode_unsigned(value | flags, 14) == value


def test_known_words():
    assert codec.decode_signed14(0x3FFF) == -1
    assert codec.decode_signed14(0x2000) == -8192
    assert codec.decode_signed14(0x1FFF) == 8191
    assert codec.decode_signed14(0x8000 | 0x3FFF) == -1
    assert codec.decode_signed12(0x0FFF) == -1
    assert codec.decode_signed12(0x0800) == -2048
    # ND is bit 15 and EA bit 14 (the kernel header's bit 14 for ND is the known mistake).
    assert codec.new_data(0x8000) and not codec.alarm(0x8000)
    assert codec.alarm(0x4000) and not codec.new_data(0x4000)


def _burst(**fields: int) -> list[int]:
    order = ["supply", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz", "temp", "aux"]
    words = [0] * 12
    for name, value in fields.items():
        bits = 12 if name in ("temp",) else 14
        words[order.index(name)] = (
            value if name in ("supply", "aux") else codec.encode_signed(value, bits)
        )
    return words


@pytest.mark.parametrize(("rng", "dps"), [(300, 1.0), (150, 0.5), (75, 0.25)])
def test_gyro_scale_by_range(rng, dps):
    v = codec.decode_burst(_burst(supply=2068, gx=20, gy=-20, gz=0, mx=1), rng)
    assert v.gyro_dps == pytest.approx((dps, -dps, 0.0), abs=1e-12)


def test_scale_factors_of_every_output():
    v = codec.decode_burst(
        _burst(supply=2068, ax=300, ay=-3, az=-300, mx=2000, my=-200, mz=820, temp=-7, aux=1241)
    )
    assert v.supply_v == pytest.approx(5.0, abs=2e-3)  # REFERENCE: 5 V = 2068
    assert v.accel_g == pytest.approx((0.999, -0.00999, -0.999), abs=1e-9)
    assert v.mag_gauss == pytest.approx((1.0, -0.1, 0.41), abs=1e-9)
    assert v.temp_c == pytest.approx(25.0 - 0.98, abs=1e-9)
    assert v.aux_v == pytest.approx(1.0, abs=1e-3)
    assert v.valid


def test_burst_flags_and_validity():
    words = _burst(supply=2068, gx=5, mx=3)
    assert not codec.decode_burst(words).new_data
    words[1] |= r.FLAG_ND
    words[7] |= r.FLAG_EA
    v = codec.decode_burst(words)
    assert v.new_data and v.alarm
    assert not codec.decode_burst([0xFFFF] * 12).valid
    assert not codec.decode_burst([0] * 12).valid
    assert codec.decode_burst(_burst(supply=2068, mx=0, my=0, mz=0)).mag_gauss is None


# --- DIAG_STAT and control words ---------------------------------------------------------------


def test_diag_decoding():
    assert codec.decode_diag(0).ok and str(codec.decode_diag(0)) == "ok"
    d = codec.decode_diag(1 << 3)
    assert d.spi_failure and d.flags == ("SPI communication failure",)
    d = codec.decode_diag(1 << 5 | 1 << 12)
    assert d.self_test_failed and "X gyro self-test failed" in d.flags
    assert codec.decode_diag(1 << 15).flags == ("Z accel self-test failed",)
    assert codec.decode_diag(1).supply_out_of_range and codec.decode_diag(2).supply_out_of_range
    assert codec.decode_diag(1 << 4).over_range
    assert not codec.decode_diag(1 << 8).self_test_failed


@given(WORD)
def test_diag_flag_names_match_bits(word):
    flags = codec.decode_diag(word).flags
    assert len(flags) == sum(1 for b in r.DIAG_BITS if word >> b & 1)


def test_sens_avg_words():
    assert codec.sens_avg_word(300, 4) == 0x0402
    assert codec.sens_avg_word(150, 4) == 0x0202
    assert codec.sens_avg_word(75, 16) == 0x0104
    assert codec.parse_sens_avg(0x0402) == (300, 4)
    assert codec.parse_sens_avg(0x0104) == (75, 16)
    with pytest.raises(ValueError, match="at least 4"):
        codec.sens_avg_word(150, 2)
    with pytest.raises(ValueError, match="power of two"):
        codec.sens_avg_word(300, 3)
    with pytest.raises(ValueError):
        codec.sens_avg_word(200, 4)
    with pytest.raises(ValueError):
        codec.parse_sens_avg(0x0002)


def test_sample_period_words():
    assert codec.smpl_prd_period_s(0x0001) == pytest.approx(1 / 819.2, rel=1e-4)
    assert codec.smpl_prd_for_rate(819.2) == 0x0001
    assert codec.smpl_prd_for_rate(100.0) == 0x000F  # 102.4 Hz, nearest
    assert codec.smpl_prd_period_s(0x0080) == pytest.approx(18.921e-3)
    slow = codec.smpl_prd_for_rate(1.0)
    assert slow & 0x80 and abs(1 / codec.smpl_prd_period_s(slow) - 1.0) < 0.05
    assert not codec.smpl_prd_low_power(0x0009)
    assert codec.smpl_prd_low_power(0x000A) and codec.smpl_prd_low_power(0x0080)
    with pytest.raises(ValueError):
        codec.smpl_prd_for_rate(2000.0)


# --- vectorized decode -------------------------------------------------------------------------


def _same(a: float | None, b: float) -> bool:
    if a is None:
        return math.isnan(b)
    return a == pytest.approx(b, abs=1e-12)


@given(
    hnp.arrays(np.uint16, st.tuples(st.integers(1, 8), st.just(12)), elements=WORD),
    st.sampled_from([75, 150, 300]),
)
def test_vectorized_decode_equals_scalar(words, rng):
    block = codec.decode_burst_block(words, rng)
    assert len(block) == words.shape[0]
    for i, row in enumerate(words.tolist()):
        v = codec.decode_burst(row, rng)
        assert v.supply_v == pytest.approx(block.supply_v[i])
        assert v.gyro_dps == pytest.approx(tuple(block.gyro_dps[i]))
        assert v.accel_g == pytest.approx(tuple(block.accel_g[i]))
        mag = v.mag_gauss or (None, None, None)
        assert all(_same(a, b) for a, b in zip(mag, block.mag_gauss[i], strict=True))
        assert v.temp_c == pytest.approx(block.temp_c[i])
        assert v.aux_v == pytest.approx(block.aux_v[i])
        assert (v.new_data, v.alarm, v.valid) == (
            block.new_data[i],
            block.alarm[i],
            block.valid[i],
        )


def test_vectorized_decode_marks_bus_failures():
    words = np.array([[0xFFFF] * 12, [0] * 12, _burst(supply=2068, mx=5)], dtype=np.uint16)
    assert codec.decode_burst_block(words).valid.tolist() == [False, False, True]


# --- mounting ----------------------------------------------------------------------------------


def test_mounting_maps_sensor_axes_to_car_axes():
    m = Mounting.parse(["-y", "+x", "+z"])
    assert m.apply((1.0, 2.0, 3.0)) == (-2.0, 1.0, 3.0)
    assert np.allclose(m.matrix @ [1.0, 2.0, 3.0], [-2.0, 1.0, 3.0])
    assert m.axes() == ["-y", "+x", "+z"]
    assert Mounting.parse(["x", "y", "z"]).identity
    upside_down = Mounting.parse(["+x", "-y", "-z"])
    assert upside_down.apply((0.0, 0.0, -1.0)) == (0.0, 0.0, 1.0)


@pytest.mark.parametrize(
    "axes", [["-x", "+y", "+z"], ["+x", "+x", "+z"], ["+x", "+y"], ["+w", "+y", "+z"], "xyz"]
)
def test_mounting_rejects_impossible_mountings(axes):
    with pytest.raises(ValueError):
        Mounting.parse(axes)


@given(
    hnp.arrays(np.uint16, st.tuples(st.integers(1, 5), st.just(12)), elements=WORD),
    st.permutations([0, 1, 2]),
    st.tuples(*[st.sampled_from([-1, 1])] * 3),
)
def test_vectorized_mounting_equals_scalar(words, perm, signs):
    m = Mounting(tuple(perm), signs)
    block = codec.decode_burst_block(words, 300, m.permutation, m.signs)
    for i, row in enumerate(words.tolist()):
        v = codec.decode_burst(row)
        assert m.apply(v.gyro_dps) == pytest.approx(tuple(block.gyro_dps[i]))
        assert m.apply(v.accel_g) == pytest.approx(tuple(block.accel_g[i]))
