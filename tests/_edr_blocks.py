"""Raw blocks of a sim event scenario as the acquisition thread hands them on: the ADIS16405
driver reading a FakeSpiDev over the scenario's world with its kerb strikes and collisions
(sim.pulsed.PulsedImu), on a hand-stepped clock, 40 frames a block at `rate_hz`."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from gyrogate.drivers.adis16405.device import Adis16405
from gyrogate.records import GpsFix
from gyrogate.sim.adis16405 import FakeSpiDev
from gyrogate.sim.clock import ManualClock
from gyrogate.sim.pulsed import PulsedImu
from gyrogate.sim.world import World

FRAMES = 40


@dataclass
class Block:
    index: int
    words: np.ndarray
    t_unix_s: np.ndarray


class EmulatedCar:
    """The IMU (through its driver) and the GPS of `scenario`, from sim time `t_start_s`."""

    def __init__(self, scenario: str = "events5", t_start_s: float = 0.0, rate_hz: float = 240.0):
        self.world = World.from_scenario(scenario)
        self.clock = ManualClock(t_start_s)
        spi = FakeSpiDev(0, 0, source=PulsedImu(self.world), clock=self.clock)
        spi.mode, spi.max_speed_hz = 3, 1_000_000
        self.imu = Adis16405(spi)
        self.gps = self.world.gps_source()
        self.t0_unix_s = self.world.scenario.gps.t0_unix_s
        self.rate_hz = rate_hz
        self._index = 0
        self._next_fix_s = float(np.ceil(t_start_s))

    @property
    def gyro_range_dps(self) -> int:
        return self.imu.config.gyro_range_dps

    def blocks(self, t_stop_s: float) -> Iterator[tuple[Block, list[GpsFix]]]:
        """Each block up to sim time t_stop_s with the GPS fixes (1 Hz) that fell in it."""
        dt = 1.0 / self.rate_hz
        while self.clock.now_s() < t_stop_s:
            words = np.zeros((FRAMES, 12), dtype=np.uint16)
            t = np.zeros(FRAMES)
            fixes = []
            for row in range(FRAMES):
                self.clock.advance(dt)
                now = self.clock.now_s()
                self.imu.read_burst_into(words, row)
                t[row] = self.t0_unix_s + now
                if now >= self._next_fix_s:
                    fixes.append(self.gps.fix(self._next_fix_s))
                    self._next_fix_s += 1.0
            yield Block(self._index, words, t), fixes
            self._index += 1
