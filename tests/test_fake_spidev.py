"""FakeSpiDev at the frame level: what a spidev user sees of the emulated ADIS16405."""

from __future__ import annotations

import pytest

from gyrogate.drivers.adis16405 import codec
from gyrogate.drivers.adis16405 import registers as r
from gyrogate.sim.adis16405 import FakeSpiDev
from gyrogate.sim.clock import ManualClock
from gyrogate.sim.source import ImuReading

PERIOD_S = 2 * r.SMPL_PRD_BASE_FAST_S  # default SMPL_PRD = 1


class ConstantImu:
    def __init__(self, gyro=(0.0, 0.0, 0.0), supply_v: float = 5.0, mag=(0.2, 0.0, 0.4)):
        self.reading = ImuReading(gyro, (0.0, 0.0, -1.0), mag, 25.0, supply_v)

    def sample(self, t_s: float) -> ImuReading:
        return self.reading


class TimeLog:
    def __init__(self) -> None:
        self.times: list[float] = []

    def sample(self, t_s: float) -> ImuReading:
        self.times.append(t_s)
        return ImuReading((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.2, 0.0, 0.4), 25.0)


def fake(source=None, faults=(), t0: float = 0.0) -> tuple[ManualClock, FakeSpiDev]:
    clock = ManualClock(t0)
    dev = FakeSpiDev(source=source, clock=clock, faults=faults)
    dev.open(0, 0)
    dev.mode = 3
    dev.max_speed_hz = 1_000_000
    return clock, dev


def words(dev: FakeSpiDev, *cmds: int) -> list[int]:
    """One transfer of 16-bit commands (chip select held), answers as words."""
    tx = list(codec.words_to_bytes(cmds))
    return codec.words_from_bytes(dev.xfer2(tx))


def read(dev: FakeSpiDev, addr: int) -> int:
    """Read with one frame per transfer, as a driver does."""
    words(dev, addr << 8)
    return words(dev, 0x0000)[0]


def write(dev: FakeSpiDev, addr: int, value: int) -> None:
    for frame in (codec.write_frames(addr, value)[0:2], codec.write_frames(addr, value)[2:4]):
        dev.xfer2(list(frame))


def burst(dev: FakeSpiDev) -> list[int]:
    rx = dev.xfer2(list(codec.burst_frame()))
    return codec.words_from_bytes(rx)[1:]


# --- the spidev surface ------------------------------------------------------------------------


def test_constructible_with_no_arguments_like_spidev():
    dev = FakeSpiDev()
    with pytest.raises(OSError):
        dev.xfer2([0x56, 0x00])
    dev.open(0, 0)
    assert (dev.mode, dev.bits_per_word, dev.lsbfirst, dev.cshigh) == (0, 8, False, False)
    dev.mode = 3
    dev.max_speed_hz = 1_000_000
    assert words(dev, 0x5600, 0x0000)[1] == 0x4015
    assert len(dev.readbytes(4)) == 4
    dev.writebytes([0x00, 0x00])
    assert codec.words_from_bytes(dev.xfer([0x56, 0x00, 0x00, 0x00]))[1] == 0x4015
    dev.close()


def test_spidev_style_constructor_opens():
    dev = FakeSpiDev(0, 1, clock=ManualClock())
    dev.mode = 3
    assert codec.words_from_bytes(dev.xfer2([0x56, 0, 0, 0], 1_000_000))[1] == 0x4015


# --- latency and burst -------------------------------------------------------------------------


def test_one_frame_latency_within_and_across_transfers():
    _, dev = fake()
    assert words(dev, 0x5600, 0x3400, 0x3600, 0x3800, 0x0000) == [0, 0x4015, 0x0006, 0x0001, 0x0402]
    # Across transfers: the first frame returns the answer to the previous transfer's last.
    assert words(dev, 0x5600) == [0]
    assert words(dev, 0x3800) == [0x4015]
    assert words(dev, 0x0000) == [0x0402]


def test_burst_word_order_values_and_flags():
    clock, dev = fake(ConstantImu(gyro=(1.0, -2.0, 3.0)))
    clock.advance(0.01)
    w = burst(dev)
    assert len(w) == 12
    assert all(x & r.FLAG_ND for x in w)
    assert not any(x & r.FLAG_EA for x in w)
    assert codec.decode_unsigned(w[0], 14) == 2068  # 5.0 V / 2.418 mV
    assert [codec.decode_signed14(x) for x in w[1:10]] == [20, -40, 60, 0, 0, -300, 400, 0, 800]
    assert codec.decode_signed12(w[10]) == 0  # 25 C
    assert w[11] & 0x0FFF == 0
    # A second burst before the next internal sample: same values, ND clear on all words.
    again = burst(dev)
    assert [x & 0x3FFF for x in again] == [x & 0x3FFF for x in w]
    assert not any(x & r.FLAG_ND for x in again)
    clock.advance(PERIOD_S)
    assert all(x & r.FLAG_ND for x in burst(dev))


def test_burst_ends_with_chip_select():
    clock, dev = fake()
    clock.advance(0.01)
    rx = codec.words_from_bytes(dev.xfer2([0x3E, 0x00, 0x00, 0x00, 0x00, 0x00]))
    assert codec.decode_unsigned(rx[1], 14) == 2068  # SUPPLY
    assert rx[2] & 0x3FFF == 0  # XGYRO
    # The burst ended with the transfer: the next frames are commands again.
    assert words(dev, 0x5600, 0x0000)[1] == 0x4015


def test_nd_per_register_and_burst_clears_all():
    clock, dev = fake()
    clock.advance(0.01)
    assert read(dev, r.XGYRO_OUT) & r.FLAG_ND
    assert not read(dev, r.XGYRO_OUT) & r.FLAG_ND
    assert read(dev, r.ZACCL_OUT) & r.FLAG_ND  # its own ND is untouched by XGYRO's read
    clock.advance(PERIOD_S)
    burst(dev)
    assert not read(dev, r.YGYRO_OUT) & r.FLAG_ND


# --- writes and the sample clock ---------------------------------------------------------------


def test_writes_are_one_byte_per_frame_by_address():
    _, dev = fake()
    dev.xfer2([0xB8, 0x01])  # low byte only
    assert dev.register(r.SENS_AVG) == 0x0401
    # Bytes sent to the wrong halves make a different register: range 010, 16 taps.
    dev.xfer2([0xB8, 0x04])
    dev.xfer2([0xB9, 0x02])
    assert dev.register(r.SENS_AVG) == 0x0204
    assert read(dev, r.SENS_AVG) == 0x0204


def test_sens_avg_range_changes_the_lsb():
    clock, dev = fake(ConstantImu(gyro=(10.0, 0.0, 0.0)))
    clock.advance(0.01)
    assert codec.decode_signed14(burst(dev)[1]) == 200
    write(dev, r.SENS_AVG, 0x0104)  # +-75 deg/s, 16 taps
    dev.max_speed_hz = 1_000_000
    clock.advance(0.05)
    assert codec.decode_signed14(burst(dev)[1]) == 800


def test_smpl_prd_sets_the_internal_sample_period():
    clock, dev = fake(t0=1.0)
    dev.max_speed_hz = 300_000
    write(dev, r.SMPL_PRD, 0x000F)
    assert dev.sample_period_s == pytest.approx(16 * 0.61035e-3)
    write(dev, r.SMPL_PRD, 0x0080)
    assert dev.sample_period_s == pytest.approx(18.921e-3)
    burst(dev)
    clock.advance(18.0e-3)
    assert not burst(dev)[1] & r.FLAG_ND
    clock.advance(1.0e-3)
    assert burst(dev)[1] & r.FLAG_ND


def test_source_is_sampled_at_the_sample_instants():
    log = TimeLog()
    clock, dev = fake(log)
    write(dev, r.SENS_AVG, 0x0400)  # one tap: one source call per new sample
    log.times.clear()
    for i in range(1, 101):
        clock.set(i / 240)
        burst(dev)
    assert len(log.times) == 100
    for t_read, t_sample in zip([i / 240 for i in range(1, 101)], log.times, strict=True):
        k = t_sample / PERIOD_S
        assert k == pytest.approx(round(k), abs=1e-6)  # on an internal sample instant
        assert 0 <= t_read - t_sample < PERIOD_S  # the latest one before the read
    assert log.times == sorted(log.times)


def test_four_taps_sample_the_four_latest_instants():
    log = TimeLog()
    clock, dev = fake(log)
    clock.set(1.0)
    burst(dev)
    assert len(log.times) == 4
    assert [round(t / PERIOD_S) for t in log.times] == list(
        range(816, 820)
    )  # 1.0 s / period = 819.2


def test_gyro_offsets_and_autonull():
    clock, dev = fake(ConstantImu(gyro=(2.0, 0.0, -1.0)))
    write(dev, r.XGYRO_OFF, 80)  # +1.0 deg/s at 0.0125 deg/s per LSB
    clock.advance(0.01)
    assert codec.decode_signed14(burst(dev)[1]) == 60  # (2 + 1) / 0.05
    dev.xfer2([0xBE, 0x01])
    clock.advance(0.01)
    assert [codec.decode_signed14(x) for x in burst(dev)[1:4]] == [0, 0, 0]
    assert codec.sign_extend(read(dev, r.XGYRO_OFF), 13) == -160
    assert codec.sign_extend(read(dev, r.ZGYRO_OFF), 13) == 80


def test_quantization_rounds_to_the_lsb():
    clock, dev = fake(ConstantImu(gyro=(0.07, 0.08, -0.07)))
    clock.advance(0.01)
    assert [codec.decode_signed14(x) for x in burst(dev)[1:4]] == [1, 2, -1]


# --- DIAG_STAT, EA, limits ---------------------------------------------------------------------


def test_saturation_and_over_range_flag():
    clock, dev = fake(ConstantImu(gyro=(500.0, -500.0, 0.0)))
    clock.advance(0.01)
    w = burst(dev)
    assert w[1] & 0x3FFF == 0x1FFF and w[2] & 0x3FFF == 0x2000
    assert w[1] & r.FLAG_EA and w[5] & r.FLAG_EA
    assert read(dev, r.DIAG_STAT) == 1 << 4


def test_diag_clears_on_read_and_relatches_while_the_cause_lasts():
    clock, dev = fake(ConstantImu(supply_v=5.4))
    clock.advance(0.01)
    assert burst(dev)[0] & r.FLAG_EA
    assert read(dev, r.DIAG_STAT) == 1 << 1  # supply above 5.25 V
    assert read(dev, r.DIAG_STAT) == 0
    assert not burst(dev)[0] & r.FLAG_EA
    clock.advance(PERIOD_S)
    assert burst(dev)[0] & r.FLAG_EA


@pytest.mark.parametrize(
    ("setup", "speed_hz"),
    [
        (lambda d: setattr(d, "mode", 0), 1_000_000),
        (lambda d: setattr(d, "lsbfirst", True), 1_000_000),
        (lambda d: None, 3_000_000),
    ],
)
def test_spi_limits_corrupt_and_flag(setup, speed_hz):
    _, dev = fake()
    setup(dev)
    rx = codec.words_from_bytes(dev.xfer2([0x56, 0x00, 0x00, 0x00], speed_hz))
    assert rx[1] != 0x4015
    dev.mode, dev.lsbfirst = 3, False
    words(dev, 0x5600)  # flush the garbage pending word
    assert words(dev, 0x3C00, 0x0000)[1] & 1 << 3  # SPI failure
    assert words(dev, 0x5600, 0x0000)[1] == 0x4015


def test_corrupt_transfers_execute_nothing():
    _, dev = fake()
    dev.mode = 1
    dev.xfer2([0xBE, 0x80])  # a reset, in the wrong mode
    dev.mode = 3
    assert dev.register(r.SMPL_PRD) == 0x0001
    words(dev, 0x0000)
    assert words(dev, 0x5600, 0x0000)[1] == 0x4015  # not busy resetting


def test_burst_above_1mhz_corrupts_words():
    clock, dev = fake()
    clock.advance(0.01)
    rx = codec.words_from_bytes(dev.xfer2(list(codec.burst_frame()), 1_500_000))
    assert codec.decode_unsigned(rx[1], 14) != 2068 or rx[2:] != [0x8000] * 11
    assert read(dev, r.DIAG_STAT) & 1 << 3


def test_low_power_rates_need_300khz():
    _, dev = fake()
    dev.max_speed_hz = 300_000
    write(dev, r.SMPL_PRD, 0x0010)
    read(dev, r.DIAG_STAT)
    dev.max_speed_hz = 1_000_000
    assert words(dev, 0x5600, 0x0000)[1] != 0x4015
    dev.max_speed_hz = 300_000
    words(dev, 0x0000)
    assert words(dev, 0x5600, 0x0000)[1] == 0x4015


def test_odd_byte_count_is_an_spi_failure():
    _, dev = fake()
    dev.xfer2([0x56, 0x00, 0x00])
    words(dev, 0x0000)
    assert words(dev, 0x3C00, 0x0000)[1] & 1 << 3


# --- commands and faults -----------------------------------------------------------------------


def test_self_test_bit_clears_itself_and_reports():
    clock, dev = fake()
    write(dev, r.MSC_CTRL, 0x0406)
    assert read(dev, r.MSC_CTRL) == 0x0406
    clock.advance(r.SELF_TEST_S)
    assert read(dev, r.MSC_CTRL) == 0x0006
    assert read(dev, r.DIAG_STAT) == 0
    dev.fail_self_test()
    write(dev, r.MSC_CTRL, 0x0406)
    clock.advance(r.SELF_TEST_S)
    assert read(dev, r.DIAG_STAT) == (1 << 5 | 1 << 12)


def test_software_reset_busy_then_defaults():
    clock, dev = fake()
    write(dev, r.SMPL_PRD, 0x0003)
    write(dev, r.XGYRO_OFF, 0x0010)
    dev.xfer2([0xBE, 0x80])
    assert words(dev, 0x5600, 0x0000) == [0, 0]
    clock.advance(r.RESET_S)
    assert words(dev, 0x5600, 0x3600, 0x1A00, 0x0000)[1:] == [0x4015, 0x0001, 0x0000]


def test_unplug_and_replug_script():
    clock, dev = fake(faults=[(1.0, "unplug"), (2.0, "replug")])
    write(dev, r.SMPL_PRD, 0x0003)
    clock.set(1.0)
    assert dev.xfer2([0x56, 0x00, 0x00, 0x00]) == [0xFF] * 4
    assert set(dev.xfer2(list(codec.burst_frame()))) == {0xFF}
    clock.set(2.0 + r.STARTUP_S / 2)
    assert set(dev.xfer2([0x56, 0x00, 0x00, 0x00])) == {0}
    dev.xfer2([0xB6, 0x05])  # ignored while starting up
    clock.set(2.0 + r.STARTUP_S)
    assert words(dev, 0x5600, 0x3600, 0x0000)[1:] == [0x4015, 0x0001]


def test_no_device_and_stuck_faults():
    clock, dev = fake(faults=[(0.0, "no_device")])
    assert dev.xfer2([0x56, 0x00]) == [0xFF, 0xFF]
    clock, dev = fake(ConstantImu(gyro=(1.0, 0, 0)))
    dev.set_stuck()
    clock.advance(0.01)
    assert burst(dev)[1] & 0x3FFF == 0  # frozen at power-up values
    dev.set_stuck(False)
    clock.advance(PERIOD_S)
    assert burst(dev)[1] & 0x3FFF == 20


def test_magnetometer_dropout_reads_zero():
    clock, dev = fake(ConstantImu(mag=None))
    clock.advance(0.01)
    assert [x & 0x3FFF for x in burst(dev)[7:10]] == [0, 0, 0]


def test_bad_fault_scripts_are_refused():
    with pytest.raises(ValueError, match="unplug"):
        FakeSpiDev(faults=[(1.0, "explode")])


# --- precomputed mode --------------------------------------------------------------------------


class WavyImu:
    """A pure function of time reaching every corner: saturating gyro and accelerometer, a
    supply crossing both limits, magnetometer dropouts; it counts its calls."""

    def __init__(self) -> None:
        self.calls = 0

    def sample(self, t_s: float) -> ImuReading:
        import math

        self.calls += 1
        w = math.sin(37.0 * t_s) + 0.3 * math.sin(911.0 * t_s)
        mag = None if math.sin(5.0 * t_s) > 0.9 else (0.3 * w, -0.2, 0.45 + 0.1 * w)
        return ImuReading(
            (500.0 * w, -3.21 * w, 0.017 * t_s),
            (12.0 * w, 0.5 * w, -1.0 + 0.001 * w),
            mag,
            25.0 + 40.0 * w,
            5.0 + 0.4 * math.sin(3.0 * t_s),
        )


def _script(dev: FakeSpiDev, clock: ManualClock, seconds: float) -> list[list[int]]:
    """Bursts at 240 Hz, with register reads, DIAG_STAT reads and config changes between."""
    out = []
    for i in range(round(seconds * 240)):
        clock.set(1.0 + i / 240)
        if i % 97 == 13:
            out.append([read(dev, r.XGYRO_OUT), read(dev, r.DIAG_STAT)])
        if i == 300:
            write(dev, r.SENS_AVG, codec.sens_avg_word(150, 4))
        if i == 500:
            write(dev, r.ZGYRO_OFF, 0x0123)
        if i == 700:
            dev.set_supply(4.5)
        out.append(burst(dev))
    return out


def test_precomputed_bursts_equal_the_streaming_model():
    """Bit for bit, flags included, through range, fewer taps, offset and supply changes, and
    past the table's end (streaming again); the source is not asked for anything while the
    table serves."""
    streamed_clock, streamed = fake(WavyImu(), t0=1.0)
    clock, pre = fake(WavyImu(), t0=1.0)
    for dev in (streamed, pre):
        write(dev, r.SENS_AVG, codec.sens_avg_word(300, 16))
    assert pre.precompute(3.0) == pytest.approx(3.0 / PERIOD_S, abs=2)
    calls = pre.source.calls
    assert _script(pre, clock, 2.9) == _script(streamed, streamed_clock, 2.9)
    assert pre.source.calls == calls
    clock2, pre2 = fake(WavyImu(), t0=1.0)
    pre2.precompute(1.0)
    streamed_clock2, streamed2 = fake(WavyImu(), t0=1.0)
    assert _script(pre2, clock2, 3.0) == _script(streamed2, streamed_clock2, 3.0)


def test_precomputed_mode_keeps_the_phase_through_configuration_and_obeys_the_spi_rules():
    clock, dev = fake(WavyImu())
    dev.precompute(2.0)
    clock.set(0.0101)
    write(dev, r.SMPL_PRD, 0x0001)  # the period it has: the table's samples stay
    assert dev.sample_period_s == PERIOD_S
    before = dev.source.calls
    burst(dev)
    assert dev.source.calls == before
    dev.max_speed_hz = 2_000_000  # above the burst limit: corrupted words, SPI flag latched
    burst(dev)
    dev.max_speed_hz = 1_000_000
    assert read(dev, r.DIAG_STAT) & 1 << 3
    dev.unplug()
    assert burst(dev) == [0xFFFF] * 12
