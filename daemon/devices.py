"""The daemon's devices: what the service runs on, and the car's (from its settings).

The emulators' Devices come from the sim layer (app/sim_devices.py, `gyrogate run --sim`): the
daemon never imports sim. Both give the service the same things: an Adis16405 driver, the
path of the GPS serial port, the estimator's context, and how sensor timestamps map to UTC.
The service does not know which it has.

Time in simulation: the emulators follow a ScaledClock (`speed` times real time); the
acquisition loop is still paced in real time at rate_hz, so at speed X consecutive polls are
X / rate_hz simulated seconds apart (daemon/README.md, `--speed X`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

from gyrogate.daemon.service_settings import ServiceSettings
from gyrogate.drivers.adis16405 import Adis16405
from gyrogate.estimator.api import EstimatorContext
from gyrogate.log import get_logger

log = get_logger("gyrogate.daemon.devices")


@dataclass
class Devices:
    """What the service runs on.

    imu: the driver (probe/configure/read_burst_into). gps_port, gps_baud: the LEA-6S serial
    device and its present speed. context: for the estimator. time_origin: (t on the IMU
    driver's clock, UTC Unix s) of one instant; None: the host's monotonic and wall clocks.
    time_scale: sensor seconds per wall second (1 on the car). now_s: the sensor clock.
    wait_for_sample: data-ready wait (DIO1 via gpiod) or None to poll at deadlines.
    """

    imu: Adis16405
    gps_port: str
    gps_baud: int
    context: EstimatorContext
    description: str
    time_origin: tuple[float, float] | None = None
    time_scale: float = 1.0
    now_s: Callable[[], float] = time.monotonic
    wait_for_sample: Callable[[float], bool] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    _closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        for close in reversed(self._closers):
            try:
                close()
            except OSError as exc:  # spidev, the GPIO line, a pty: must not mask the shutdown
                log.warning("devices.close_failed", error=str(exc))
        self._closers.clear()


def open_car_devices(settings: ServiceSettings) -> Devices:
    """The ADIS16405 on /dev/spidev<bus>.<device> and the GPS on settings.gps.port."""
    imu_s = settings.imu
    imu = Adis16405.open(
        imu_s.spi_bus, imu_s.spi_device, speed_hz=imu_s.spi_speed_hz, mounting=imu_s.mounting
    )
    dev = Devices(
        imu=imu,
        gps_port=settings.gps.port,
        gps_baud=settings.gps.baud,
        context=EstimatorContext(declination_deg=settings.estimator.declination_deg),
        description=f"ADIS16405 on {imu.bus_name}, LEA-6S on {settings.gps.port}",
    )
    dev._closers.append(imu.close)
    d = settings.daemon
    if d.data_ready_chip and d.data_ready_line >= 0:
        dev.wait_for_sample = open_data_ready(d.data_ready_chip, d.data_ready_line, dev)
    return dev


def open_data_ready(chip: str, line: int, dev: Devices) -> Callable[[float], bool] | None:
    """A wait for rising edges of DIO1 through libgpiod's `gpiod` (v2 API), or None (with a
    log line) when the module or the line is not available: the loop then polls at
    deadlines, which is what every board without DIO1 wired does."""
    try:
        import gpiod  # only boards with DIO1 wired need it
        from gpiod.line import Edge
    except ImportError as exc:
        log.warning("data_ready.unavailable", reason=f"gpiod not importable: {exc}")
        return None
    try:
        request = gpiod.request_lines(
            chip,
            consumer="gyrogate",
            config={line: gpiod.LineSettings(edge_detection=Edge.RISING)},
        )
    except OSError as exc:
        log.warning("data_ready.unavailable", chip=chip, line=line, reason=str(exc))
        return None
    dev._closers.append(request.release)

    def wait(timeout_s: float) -> bool:
        if not request.wait_edge_events(timedelta(seconds=timeout_s)):
            return False
        request.read_edge_events()
        return True

    log.info("data_ready.enabled", chip=chip, line=line)
    return wait
