"""The daemon's Devices on the emulators, for `gyrogate run --sim` and the tests.

FakeSpiDev behind the real ADIS16405 driver, the GPS emulator on a pseudo-terminal, both on
the scenario's world and one ScaledClock: `speed` times real time, the driver stamping
samples on that clock mapped to the scenario's UTC (the GPS emulator's fixes use the same
origin), so IMU and GPS agree and the estimator integrates true simulated dt. The
acquisition loop is still paced in real time at rate_hz (daemon/README.md, `--speed X`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from gyrogate.app.config import GatewaySettings
from gyrogate.daemon.devices import Devices
from gyrogate.drivers.adis16405 import Adis16405
from gyrogate.estimator.api import EstimatorContext
from gyrogate.sim.adis16405 import FakeSpiDev
from gyrogate.sim.clock import ScaledClock
from gyrogate.sim.gps import GpsEmulator
from gyrogate.sim.pulsed import PulsedImu
from gyrogate.sim.world import World

__all__ = ["open_sim_devices"]


def open_sim_devices(
    settings: GatewaySettings,
    scenario: str,
    *,
    speed: float = 1.0,
    start_s: float = 0.0,
    imu_faults: Sequence[Sequence[Any]] = (),
    gps_faults: Sequence[Any] = (),
    seed: int | None = None,
) -> Devices:
    """The emulators on the scenario's world: FakeSpiDev behind the driver, the GPS emulator
    on a pty. speed: simulated seconds per wall second. start_s: where in the drive to
    begin (s). imu_faults: FakeSpiDev script [(t_s, action, *args)]; gps_faults: GpsFault
    list; both in the drive's simulated seconds."""
    world = World.from_scenario(scenario, seed=seed)
    clock = ScaledClock(speed=speed, start_s=start_s)
    # the scenario's kerb strikes and collisions at each sample, as a crash gives them on the car
    spi = FakeSpiDev(0, 0, source=PulsedImu(world), clock=clock, faults=list(imu_faults))

    def sleep(d: float) -> None:
        time.sleep(d / speed)

    imu = Adis16405(
        spi,
        bus_name="emulated spidev0.0",
        speed_hz=settings.imu.spi_speed_hz,
        mounting=world.scenario.imu.mounting,
        monotonic=clock.now_s,
        sleep=sleep,
    )
    emu = GpsEmulator(world.gps_source(), clock, rate_hz=1.0, baud=9600, faults=sorted(gps_faults))
    emu.start()
    decl = settings.estimator.declination_deg
    context = EstimatorContext(
        declination_deg=world.declination_deg if decl is None else decl,
        mag_field_gauss=world.field_norm_gauss,
        mag_dip_deg=world.dip_deg,
    )
    dev = Devices(
        imu=imu,
        gps_port=emu.port,
        gps_baud=9600,
        context=context,
        description=f"emulators on scenario {world.scenario.name} at {speed:g}x",
        time_origin=(0.0, world.scenario.gps.t0_unix_s),
        time_scale=speed,
        now_s=clock.now_s,
        extra={"world": world, "clock": clock, "spi": spi, "gps_emulator": emu},
    )
    dev._closers.append(emu.close)
    return dev
