"""The streaming IMU with the scenario's kerb strikes and collisions in it.

`World.imu_source()` streams the drive's motion only; the half-sine pulses of `kerb` and
`collision` events (`motion.pulse_specific_force_g`) are tens of milliseconds and are made
at the sample rate, which `generate_drive` does for a whole drive. `PulsedImu` adds them at
each instant the ADIS16405 emulator samples, in the sensor's axes, so a `FakeSpiDev` over it
gives the raw words a crash gives on the car: what the event data recorder is tested with.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gyrogate.sim.motion import pulse_specific_force_g
from gyrogate.sim.source import ImuReading, ImuSource
from gyrogate.sim.world import World


class PulsedImu:
    """`ImuSource` of `world` (a World) plus its pulses; `source` defaults to a fresh
    `world.imu_source()`."""

    def __init__(self, world: World, source: ImuSource | None = None) -> None:
        self._world = world
        self._source = source if source is not None else world.imu_source()
        self._mounting = world.imu_model.mounting
        self._windows = [
            (e.t_s, e.t_s + e.duration_s)
            for e in world.scenario.events
            if e.kind in ("kerb", "collision")
        ]

    def sample(self, t_s: float) -> ImuReading:
        reading = self._source.sample(t_s)
        if not any(lo <= t_s <= hi for lo, hi in self._windows):
            return reading
        pulse_car = pulse_specific_force_g(self._world.scenario, np.array([t_s]))[0]
        extra = pulse_car @ self._mounting.T
        accel = tuple(float(a + b) for a, b in zip(reading.accel_g, extra, strict=True))
        return dataclasses.replace(reading, accel_g=accel)
