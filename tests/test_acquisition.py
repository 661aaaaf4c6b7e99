"""The acquisition thread on the emulated ADIS16405, in hand-stepped time."""

import threading

import numpy as np
import pytest

from gyrogate.daemon.acquisition import AcquisitionThread
from gyrogate.drivers.adis16405 import Adis16405
from gyrogate.sim.adis16405 import FakeSpiDev
from gyrogate.sim.clock import ManualClock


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
            acq._stop.set()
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
