"""The acquisition thread on the emulated ADIS16405, in hand-stepped time."""

import threading

import numpy as np
import pytest

from gyrogate.daemon.acquisition import AcquisitionThread
from gyrogate.drivers.adis16405 import Adis16405
from gyrogate.drivers.adis16405 import registers as r
from gyrogate.sim.adis16405 import FakeSpiDev
from gyrogate.sim.clock import ManualClock


def halt_from_inside(acq: AcquisitionThread) -> None:
    """What stop() does, without its join: called on the acquisition thread itself."""
    acq._stop.set()
    acq._interrupt.set()


def run_polls(sample_rate_hz: float, polls: int, rate_hz: float = 240.0):
    clock = ManualClock(1.0)
    spi = FakeSpiDev(0, 0, clock=clock)
    imu = Adis16405(spi, bus_name="fake", monotonic=clock.now_s, sleep=clock.advance)
    imu.probe()
    imu.configure(sample_rate_hz=sample_rate_hz, filter_taps=1, gyro_range_dps=300)
    blocks = []
    done = threading.Event()

    def sleep(dt):
        clock.advance(dt)
        if acq.stats.polls >= polls:
            halt_from_inside(acq)
            done.set()

    acq = AcquisitionThread(
        imu.read_burst_into,
        blocks.append,
        rate_hz=rate_hz,
        realtime_priority=None,
        monotonic=clock.now_s,
        sleep=sleep,
    )
    acq.start()
    assert done.wait(30)
    acq.stop()
    return acq, blocks, imu


def test_blocks_of_40_with_a_partial_last_block_and_true_timestamps():
    acq, blocks, imu = run_polls(819.2, polls=100)
    n = acq.stats.polls
    assert n >= 100 and [len(b.words) for b in blocks] == [40, 40, n - 80]
    t = np.concatenate([b.t_mono_s for b in blocks])
    assert np.diff(t) == pytest.approx(1 / 240.0, abs=1e-9)
    assert acq.stats.repeated == 0 and acq.stats.missed == 0
    decoded = imu.decode_block(np.concatenate([b.words for b in blocks]))
    assert decoded.new_data.all()
    assert decoded.accel_g[:, 2] == pytest.approx(-1.0, abs=0.01)
    wall = np.concatenate([b.t_unix_s for b in blocks])
    assert np.diff(wall) == pytest.approx(np.diff(t), abs=1e-6)


def test_a_sensor_slower_than_the_poll_shows_as_repeated_samples():
    acq, blocks, imu = run_polls(102.4, polls=2400)  # 10 s at 240 Hz
    words = np.concatenate([b.words for b in blocks])
    new = int(imu.decode_block(words).new_data.sum())
    assert new == pytest.approx(1024, abs=2)  # one new sample per internal sample
    assert acq.stats.repeated == acq.stats.polls - new == len(words) - new


class ScriptedBus:
    """A bus answering each burst with the next of `bursts` ((N, 12) words), as spidev would:
    the command frame's answer (zero), then the words big-endian. Each transfer takes 50 us
    of `clock`, so a transfer's midpoint is a time of its own."""

    mode = 3

    def __init__(self, bursts: np.ndarray, clock: ManualClock) -> None:
        self._rx = [
            [0, 0] + [b for w in row for b in (w >> 8, w & 0xFF)] for row in bursts.tolist()
        ]
        self._clock = clock
        self.transfers = 0

    def xfer2(self, tx, speed_hz=0, delay_usec=0, bits_per_word=0):
        assert len(tx) == 26 and tx[:2] == [0x3E, 0x00]
        self._clock.advance(50e-6)
        rx = self._rx[self.transfers]
        self.transfers += 1
        return list(rx)

    def close(self):
        pass


def random_bursts(seed: int, n: int) -> np.ndarray:
    """Random words with every flag combination, 14- and 12-bit extremes (saturation), and
    whole frames of all ones (nothing on the bus) and all zeros (starting up)."""
    rng = np.random.default_rng(seed)
    words = rng.integers(0, 0x10000, size=(n, 12), dtype=np.int64)
    extremes = np.array([0x1FFF, 0x2000, 0x3FFF, 0x0000, 0x07FF, 0x0800, 0x0FFF])
    pick = rng.random((n, 12)) < 0.3
    words[pick] = rng.choice(extremes, size=int(pick.sum()))
    flags = rng.choice([0, r.FLAG_ND, r.FLAG_EA, r.FLAG_ND | r.FLAG_EA], size=(n, 12))
    words[pick] |= flags[pick]
    words[rng.random(n) < 0.05] = 0xFFFF
    words[rng.random(n) < 0.05] = 0x0000
    words[rng.random(n) < 0.05, 7:10] &= 0xC000  # magnetometer lost: zero data, flags kept
    return words.astype(np.uint16)


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("mounting", [("+x", "+y", "+z"), ("-y", "+z", "-x")])
def test_block_path_equals_the_per_sample_decode(seed, mounting):
    """The loop stores each burst's bytes and cuts the words out per block: the words, times,
    ND counts and every decoded value equal the per-sample path's (read_burst_words, the
    transfer's midpoint, decode_burst), exactly."""
    n = 97  # two full blocks and a partial one
    bursts = random_bursts(seed, n)
    clock = ManualClock(5.0)
    imu = Adis16405(ScriptedBus(bursts, clock), mounting=mounting, monotonic=clock.now_s)
    blocks = []

    def sleep(dt):
        clock.advance(dt)
        if acq.stats.polls == n - 1:
            halt_from_inside(acq)

    acq = AcquisitionThread(
        imu.read_burst_into,
        blocks.append,
        realtime_priority=None,
        monotonic=clock.now_s,
        sleep=sleep,
        time_origin=(5.0, 1.7e9),
    )
    assert acq._raw_read is not None  # the driver's byte path, not read_burst_into
    acq.start()
    acq._thread.join(30)
    assert acq._thread.name == "gyrogate-acq"
    assert [len(b.words) for b in blocks] == [40, 40, 17]
    words = np.concatenate([b.words for b in blocks])
    t_mono = np.concatenate([b.t_mono_s for b in blocks])

    # The per-sample path on the same answers at the same times.
    ref_clock = ManualClock(5.0)
    ref = Adis16405(ScriptedBus(bursts, ref_clock), mounting=mounting, monotonic=ref_clock.now_s)
    frames = []
    for t in t_mono:
        ref_clock.set(t - 25e-6)
        frames.append(ref.burst_read())
    assert words.dtype == np.uint16 and words.tolist() == [list(f.words) for f in frames]
    assert t_mono.tolist() == [f.t_s for f in frames]
    assert acq.stats.repeated == sum(not f.new_data for f in frames)

    block = imu.decode_block(words)
    for i, f in enumerate(frames):
        assert block.gyro_dps[i].tolist() == list(f.gyro_dps)
        assert block.accel_g[i].tolist() == list(f.accel_g)
        if f.mag_gauss is None:
            assert np.isnan(block.mag_gauss[i]).all()
        else:
            assert block.mag_gauss[i].tolist() == list(f.mag_gauss)
        assert (block.supply_v[i], block.temp_c[i], block.aux_v[i]) == (
            f.supply_v,
            f.temp_c,
            f.aux_v,
        )
        assert (block.new_data[i], block.alarm[i], block.valid[i]) == (
            f.new_data,
            f.alarm,
            f.valid,
        )


def test_a_rate_request_ends_the_block_and_polls_at_the_new_rate_until_released():
    """request_rate(819.2) at poll 50: the block ends there, partial; the polls after it are
    1/819.2 s apart and every new one a new sensor sample; request_rate(None) at poll 200
    brings back 240 Hz. Each block says the rate it was read at."""
    clock = ManualClock(1.0)
    spi = FakeSpiDev(0, 0, clock=clock)
    imu = Adis16405(spi, bus_name="fake", monotonic=clock.now_s, sleep=clock.advance)
    imu.probe()
    imu.configure(sample_rate_hz=819.2, filter_taps=1, gyro_range_dps=300)
    blocks = []

    def sleep(dt):
        clock.advance(dt)
        polls = acq.stats.polls
        if polls == 50:
            acq.request_rate(819.2)
        elif polls == 200:
            acq.request_rate(None)
        elif polls >= 300:
            halt_from_inside(acq)

    acq = AcquisitionThread(
        imu.read_burst_into,
        blocks.append,
        rate_hz=240.0,
        realtime_priority=None,
        monotonic=clock.now_s,
        sleep=sleep,
    )
    acq.start()
    acq._thread.join(30)
    assert not acq._thread.is_alive()
    # the request ends the block after the poll it came in (the 51st)
    assert [len(b.words) for b in blocks][:2] == [40, 11]
    rates = [b.rate_hz for b in blocks]
    assert rates[:2] == [240.0, 240.0] and 819.2 in rates and rates[-1] == 240.0
    fast = [b for b in blocks if b.rate_hz == 819.2]
    assert sum(len(b.words) for b in fast) == 150
    for b in fast:
        assert np.diff(b.t_mono_s) == pytest.approx(1 / 819.2, abs=1e-9)
    words = np.concatenate([b.words for b in fast])
    assert imu.decode_block(words).new_data.all()  # no repeated sample at the sensor's rate
    slow_after = [b for b in blocks[blocks.index(fast[-1]) + 1 :]]
    for b in slow_after:
        assert np.diff(b.t_mono_s) == pytest.approx(1 / 240.0, abs=1e-9)
    assert acq.stats.rate_switches == 2 and acq.rate_hz == 240.0
    assert acq.stats.missed == 0


def test_a_rate_request_never_hides_a_stop():
    """A stop right after a rate request still ends the thread, its partial block handed on."""
    clock = ManualClock(1.0)
    blocks = []

    def read(block, row):
        clock.advance(1e-4)
        return clock.now_s()

    def sleep(dt):
        clock.advance(dt)
        if acq.stats.polls == 7:
            acq.request_rate(819.2)
            halt_from_inside(acq)

    acq = AcquisitionThread(
        read, blocks.append, realtime_priority=None, monotonic=clock.now_s, sleep=sleep
    )
    acq.start()
    acq._thread.join(30)
    assert not acq._thread.is_alive()
    assert sum(len(b.words) for b in blocks) == 8  # the poll in progress, then the end
