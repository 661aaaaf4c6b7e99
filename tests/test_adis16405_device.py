"""The ADIS16405 driver: exact frames on a recording bus, and behaviour against FakeSpiDev."""

from __future__ import annotations

import math
import random
from collections import deque

import numpy as np
import pytest

from gyrogate.drivers.adis16405 import (
    DEFAULT_CONFIG,
    Adis16405,
    Adis16405Error,
    ProbeError,
    codec,
)
from gyrogate.drivers.adis16405 import registers as r
from gyrogate.sim.adis16405 import FakeSpiDev
from gyrogate.sim.clock import ManualClock
from gyrogate.sim.source import SOFIA_FIELD_NED_GAUSS, ImuReading

BUS = "/dev/spidev0.0"


class RecordingSpi:
    """A spidev-like object that records every transfer and answers from a script of words."""

    def __init__(self, answers: list[int] | None = None, mode: int = 0) -> None:
        self.mode = mode
        self.max_speed_hz = 125_000_000
        self.transfers: list[tuple[list[int], int, int]] = []
        self.answers = deque(answers or [])

    def xfer2(self, values, speed_hz=0, delay_usec=0, bits_per_word=0):
        self.transfers.append((list(values), speed_hz, delay_usec))
        out = []
        for _ in range(len(values) // 2):
            w = self.answers.popleft() if self.answers else 0
            out += [w >> 8, w & 0xFF]
        return out

    def frames(self) -> list[list[int]]:
        return [tx for tx, _, _ in self.transfers]


class ConstantImu:
    def __init__(self, gyro=(0.0, 0.0, 0.0), accel=(0.0, 0.0, -1.0), mag=SOFIA_FIELD_NED_GAUSS):
        self.reading = ImuReading(gyro, accel, mag, 25.0)

    def sample(self, t_s: float) -> ImuReading:
        return self.reading


class RampImu:
    """Z rate grows `slope` deg/s per second: the value read tells when the sample was taken."""

    def __init__(self, slope: float = 100.0) -> None:
        self.slope = slope
        self.times: list[float] = []

    def sample(self, t_s: float) -> ImuReading:
        self.times.append(t_s)
        return ImuReading((0.0, 0.0, self.slope * t_s), (0.0, 0.0, -1.0), (0.2, 0.0, 0.4), 25.0)


class NoisyImu:
    def __init__(self, sigma_dps: float, seed: int = 1) -> None:
        self.sigma = sigma_dps
        self.rng = random.Random(seed)

    def sample(self, t_s: float) -> ImuReading:
        g = self.rng.gauss
        return ImuReading(
            (g(0, self.sigma), g(0, self.sigma), g(0, self.sigma)),
            (0.0, 0.0, -1.0),
            (0.2, 0, 0.4),
            25,
        )


def make(source=None, faults=(), mounting=("+x", "+y", "+z"), t0: float = 0.0):
    clock = ManualClock(t0)
    fake = FakeSpiDev(0, 0, source=source, clock=clock, faults=faults)
    dev = Adis16405(
        fake, bus_name=BUS, mounting=mounting, monotonic=clock.now_s, sleep=clock.advance
    )
    return clock, fake, dev


# --- exact frames ------------------------------------------------------------------------------


def test_driver_sets_mode_3():
    spi = RecordingSpi(mode=0)
    Adis16405(spi)
    assert spi.mode == 3


def test_probe_frames_and_latency():
    spi = RecordingSpi([0x1234, r.PRODUCT_ID])  # first answer belongs to an earlier frame
    assert Adis16405(spi).probe() == 0x4015
    assert spi.frames() == [[0x56, 0x00], [0x00, 0x00]]


def test_configure_frames_and_readback():
    spi = RecordingSpi([0, 0, 0, 0, 0, 0x0001, 0x0402])
    cfg = Adis16405(spi).configure(819.2, 4, 300)
    assert spi.frames() == [
        [0xB6, 0x01],
        [0xB7, 0x00],
        [0xB8, 0x02],
        [0xB9, 0x04],
        [0x36, 0x00],
        [0x38, 0x00],
        [0x00, 0x00],
    ]
    assert all(0 < speed <= 2_000_000 for _, speed, _ in spi.transfers)
    assert cfg.sample_rate_hz == pytest.approx(819.2, rel=1e-4)


def test_configure_fails_loudly_when_readback_differs():
    spi = RecordingSpi([0, 0, 0, 0, 0, 0x0001, 0x0000])
    with pytest.raises(Adis16405Error, match=r"SENS_AVG 0x0402, read back 0x0001 0x0000"):
        Adis16405(spi, bus_name=BUS).configure(819.2, 4, 300)


def test_slow_rates_use_the_low_power_clock():
    spi = RecordingSpi([0, 0, 0, 0, 0, 0x000F, 0x0401])
    Adis16405(spi).configure(100.0, 2, 300)
    assert [tx for tx, _, _ in spi.transfers[:2]] == [[0xB6, 0x0F], [0xB7, 0x00]]
    assert all(speed <= 300_000 for _, speed, _ in spi.transfers)


def test_reset_burst_and_autonull_frames():
    spi = RecordingSpi([0, 0, r.PRODUCT_ID])
    dev = Adis16405(spi, sleep=lambda s: None)
    dev.reset()
    assert spi.frames()[0] == [0xBE, 0x80]
    spi.transfers.clear()
    dev.read_burst_words()
    ((tx, speed, _),) = spi.transfers
    assert tx == [0x3E, 0x00] + [0] * 24 and 0 < speed <= 1_000_000
    spi.transfers.clear()
    dev.autonull(settle_s=0)
    assert spi.frames()[0] == [0xBE, 0x01]
    assert spi.frames()[1:] == [[0x1A, 0], [0x1C, 0], [0x1E, 0], [0, 0]]


def test_self_test_frames():
    # DIAG (clear), MSC_CTRL read, writes, MSC_CTRL poll, DIAG read.
    answers = [0, 0, 0, 0x0006, 0, 0, 0, 0, 0x0006, 0, 0]
    spi = RecordingSpi(answers)
    result = Adis16405(spi, sleep=lambda s: None).self_test()
    frames = spi.frames()
    assert [0xB4, 0x06] in frames and [0xB5, 0x04] in frames
    assert frames.index([0xB4, 0x06]) + 1 == frames.index([0xB5, 0x04])
    assert result.passed


# --- probe errors ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("answer", "pattern"),
    [
        (0xFFFF, r"no ADIS16405 on /dev/spidev0\.0: PROD_ID \(0x56\) read 0xFFFF, all ones"),
        (0x0000, r"no ADIS16405 on /dev/spidev0\.0: .*read 0x0000, all zeros"),
        (0x4013, r"wrong device on /dev/spidev0\.0: .*read 0x4013 \(16403\), expected 0x4015"),
    ],
)
def test_probe_errors_name_the_bus_and_the_value(answer, pattern):
    dev = Adis16405(RecordingSpi([answer] * 4), bus_name=BUS)
    with pytest.raises(ProbeError, match=pattern) as info:
        dev.probe()
    assert info.value.bus == BUS and info.value.value == answer


# --- against the emulator: values --------------------------------------------------------------


def test_resting_sensor_decodes_to_physical_units():
    clock, _, dev = make()
    dev.probe()
    clock.advance(0.01)
    f = dev.burst_read()
    assert f.valid and f.new_data and not f.alarm
    assert f.gyro_dps == (0.0, 0.0, 0.0)
    assert f.accel_g == pytest.approx((0.0, 0.0, -1.0), abs=r.ACCEL_G_PER_LSB / 2)
    assert f.mag_gauss == pytest.approx(SOFIA_FIELD_NED_GAUSS, abs=r.MAG_GAUSS_PER_LSB / 2)
    assert f.temp_c == pytest.approx(25.0, abs=0.07)
    assert f.supply_v == pytest.approx(5.0, abs=r.SUPPLY_V_PER_LSB / 2)
    assert f.t_s == pytest.approx(0.01)


@pytest.mark.parametrize(("rng", "taps"), [(300, 1), (150, 4), (75, 16)])
def test_gyro_range_changes_the_scale_the_driver_uses(rng, taps):
    rate = (10.0, -20.0, 30.0) if rng > 75 else (10.0, -20.0, 60.0)
    clock, _, dev = make(ConstantImu(gyro=rate))
    cfg = dev.configure(819.2, taps, rng)
    assert (cfg.gyro_range_dps, cfg.filter_taps) == (rng, taps)
    clock.advance(0.05)
    words = dev.read_burst_words()
    lsb = r.GYRO_DPS_PER_LSB[rng]
    assert codec.decode_signed14(words[3]) == round(rate[2] / lsb)
    f = dev.burst_read()
    assert f.gyro_dps == pytest.approx(rate, abs=lsb / 2)


def test_saturation_sets_over_range():
    clock, _, dev = make(ConstantImu(gyro=(500.0, -500.0, 0.0)))
    clock.advance(0.01)
    f = dev.burst_read()
    assert f.gyro_dps[0] == pytest.approx(8191 * 0.05)
    assert f.gyro_dps[1] == pytest.approx(-8192 * 0.05)
    assert f.alarm
    assert dev.read_diag().over_range


def test_mounting_applies_to_gyro_accel_and_mag():
    src = ConstantImu(gyro=(1.0, 2.0, 3.0), accel=(0.1, 0.2, -0.9), mag=(0.2, 0.1, 0.4))
    clock, _, dev = make(src, mounting=["-y", "+x", "+z"])
    clock.advance(0.01)
    f = dev.burst_read()
    assert f.gyro_dps == pytest.approx((-2.0, 1.0, 3.0), abs=0.025)
    assert f.accel_g == pytest.approx((-0.2, 0.1, -0.9), abs=0.002)
    assert f.mag_gauss == pytest.approx((-0.1, 0.2, 0.4), abs=0.0003)
    block = dev.decode_block(np.array([f.words], dtype=np.uint16))
    assert tuple(block.gyro_dps[0]) == pytest.approx(f.gyro_dps)
    assert tuple(block.mag_gauss[0]) == pytest.approx(f.mag_gauss)


def test_block_of_40_bursts_into_a_preallocated_array():
    clock, _, dev = make(RampImu(slope=10.0))
    block = np.zeros((40, 12), dtype=np.uint16)
    times = np.zeros(40)
    for i in range(40):
        clock.advance(1 / 240)
        times[i] = dev.read_burst_into(block, i)
    decoded = dev.decode_block(block)
    assert decoded.new_data.all() and decoded.valid.all()
    assert np.allclose(times, np.arange(1, 41) / 240)
    # The z rate is 10 deg/s per second: the value read is that of the latest internal sample.
    period = codec.smpl_prd_period_s(1)
    sample_t = np.floor(times / period) * period
    assert np.allclose(decoded.gyro_dps[:, 2], 10 * sample_t, atol=0.05)


# --- ND and the sample clock -------------------------------------------------------------------


def test_240hz_reader_sees_new_data_on_every_read_of_the_default_sensor():
    clock, _, dev = make()
    dev.probe()
    for i in range(1, 1201):
        clock.set(i / 240)
        assert dev.burst_read().new_data
    assert dev.stats.repeated == 0 and dev.stats.bursts == 1200


def test_slow_sensor_repeats_samples_in_the_exact_ratio():
    clock, fake, dev = make(RampImu(slope=30.0), t0=0.5)
    cfg = dev.configure(100.0, 1, 300)
    period = 16 * r.SMPL_PRD_BASE_FAST_S
    assert cfg.sample_rate_hz == pytest.approx(102.4, rel=1e-4)
    assert fake.sample_period_s == pytest.approx(period)
    t_cfg = clock.now_s()
    dev.burst_read()  # clears ND
    reads = 2400  # 10 s at 240 Hz
    new = 0
    for i in range(1, reads + 1):
        clock.set(t_cfg + i / 240)
        f = dev.burst_read()
        new += f.new_data
        if f.new_data:
            # A new sample was taken at the last multiple of the period since configure.
            t_sample = t_cfg + math.floor(i / 240 / period) * period
            assert f.gyro_dps[2] == pytest.approx(30.0 * t_sample, abs=0.05)
    # 102.4 new samples per second for 10 s: 1024 new, 1376 repeated, exactly.
    assert new == math.floor(10.0 / period) == 1024
    assert dev.stats.repeated == reads - 1024


def test_filter_taps_reduce_white_noise_by_sqrt_taps():
    stds = {}
    for taps in (1, 16):
        clock, _, dev = make(NoisyImu(sigma_dps=1.0, seed=3))
        dev.configure(819.2, taps, 300)
        z = []
        for i in range(1, 2001):
            clock.set(i / 240)
            z.append(dev.burst_read().gyro_dps[2])
        stds[taps] = float(np.std(z))
    assert stds[1] == pytest.approx(1.0, rel=0.08)
    assert stds[1] / stds[16] == pytest.approx(4.0, rel=0.15)


# --- commands, self-test, faults ---------------------------------------------------------------


def test_self_test_passes_and_a_forced_failure_is_reported():
    clock, fake, dev = make()
    t = clock.now_s()
    result = dev.self_test()
    assert result.passed and result.diag.ok
    assert clock.now_s() - t >= r.SELF_TEST_S
    fake.fail_self_test(1 << 11)
    result = dev.self_test()
    assert not result.passed
    assert "Y gyro self-test failed" in result.diag.flags
    assert "self-test error" in result.diag.flags


def test_autonull_cancels_the_present_bias():
    bias = (1.5, -0.7, 0.3)
    clock, _, dev = make(ConstantImu(gyro=bias))
    clock.advance(0.01)
    assert dev.burst_read().gyro_dps == pytest.approx(bias, abs=0.025)
    offsets = dev.autonull()
    assert offsets == pytest.approx(tuple(-b for b in bias), abs=r.GYRO_OFF_DPS_PER_LSB / 2)
    clock.advance(0.01)
    assert dev.burst_read().gyro_dps == pytest.approx((0.0, 0.0, 0.0), abs=0.05)


def test_reset_restores_defaults_and_ensure_configured_reapplies():
    _, fake, dev = make()
    dev.configure(100.0, 1, 300)
    dev.reset()
    assert dev.config == DEFAULT_CONFIG
    assert fake.register(r.SMPL_PRD) == 0x0001
    assert dev.ensure_configured() is True
    assert fake.register(r.SMPL_PRD) == 0x000F
    assert dev.ensure_configured() is False


def test_reset_keeps_the_part_busy():
    clock, _, dev = make()
    dev.write_byte(r.GLOB_CMD, r.GLOB_CMD_RESET)
    with pytest.raises(ProbeError, match="all zeros"):
        dev.probe()
    clock.advance(r.RESET_S)
    assert dev.probe() == r.PRODUCT_ID


def test_unplug_then_replug_script():
    faults = [(1.0, "unplug"), (2.0, "replug")]
    clock, fake, dev = make(faults=faults, t0=0.5)
    dev.configure(100.0, 1, 300)
    clock.set(1.1)
    f = dev.burst_read()
    assert not f.valid and f.words == (0xFFFF,) * 12
    with pytest.raises(ProbeError, match=r"no ADIS16405 on /dev/spidev0\.0.*0xFFFF, all ones"):
        dev.probe()
    assert dev.stats.invalid == 1 and dev.lost_contact
    clock.set(2.05)  # within the start-up time
    assert dev.burst_read().words == (0,) * 12
    assert dev.probe(timeout_s=0.5) == r.PRODUCT_ID  # waits out the start-up
    assert clock.now_s() >= 2.0 + r.STARTUP_S
    assert fake.register(r.SMPL_PRD) == 0x0001  # back to defaults
    assert dev.ensure_configured() is True
    assert not dev.lost_contact
    assert fake.register(r.SMPL_PRD) == 0x000F
    clock.advance(0.02)
    assert dev.burst_read().valid


def test_alarm_and_supply_faults():
    clock, _, dev = make(faults=[(0.1, "alarm", 1 << 8), (0.2, "alarm", 0), (0.3, "supply", 4.5)])
    clock.set(0.05)
    assert not dev.burst_read().alarm
    clock.set(0.15)
    assert dev.burst_read().alarm
    assert "alarm 1" in dev.read_diag().flags
    clock.set(0.25)
    dev.read_diag()
    assert not dev.burst_read().alarm
    clock.set(0.35)
    f = dev.burst_read()
    assert f.supply_v == pytest.approx(4.5, abs=0.003) and f.alarm
    assert dev.read_diag().flags == ("supply below 4.75 V",)


def test_stuck_outputs_keep_ticking_nd():
    clock, _, dev = make(RampImu(slope=100.0), faults=[(0.5, "stuck")])
    clock.set(0.49)
    dev.burst_read()
    clock.set(0.51)
    stuck = dev.burst_read()
    for _ in range(10):
        clock.advance(1 / 240)
        f = dev.burst_read()
        assert f.new_data and f.gyro_dps == stuck.gyro_dps
