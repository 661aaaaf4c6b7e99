"""The [imu] section: the ADIS16405 on its SPI bus."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from gyrogate.drivers.adis16405.mounting import Mounting
from gyrogate.settings import setting


@dataclass(frozen=True)
class ImuSettings:
    spi_bus: int = setting(0, doc="SPI bus number (/dev/spidev<bus>.<device>)", min=0)
    spi_device: int = setting(0, doc="SPI chip select", min=0)
    spi_speed_hz: int = setting(
        1_000_000, unit="Hz", doc="SPI clock; burst reads need <= 1 MHz", min=10_000, max=2_000_000
    )
    rate_hz: float = setting(
        240.0, unit="Hz", doc="poll rate of the acquisition loop", min=1.0, max=819.2
    )
    sample_rate_hz: float = setting(
        819.2, unit="Hz", doc="the sensor's internal sample rate (SMPL_PRD)", min=0.05, max=819.2
    )
    filter_taps: int = setting(
        4, doc="SENS_AVG Bartlett filter taps (a power of two, 1..64)", min=1, max=64
    )
    gyro_range_dps: Literal[75, 150, 300] = setting(
        300, unit="deg/s", doc="gyroscope dynamic range"
    )
    mounting: list[str] = setting(
        ["+x", "+y", "+z"],
        doc="car FRD axes (forward, right, down) as signed sensor axes, e.g. ['-y','+x','+z']",
    )

    def __post_init__(self) -> None:
        if self.filter_taps & (self.filter_taps - 1):
            raise ValueError(f"filter_taps={self.filter_taps} is not a power of two")
        Mounting.parse(self.mounting)  # ValueError says what is wrong
