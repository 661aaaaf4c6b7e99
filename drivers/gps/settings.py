"""The [gps] section: the LEA-6S on its UART."""

from __future__ import annotations

from dataclasses import dataclass

from gyrogate.drivers.gps.ubx import STANDARD_BAUDS
from gyrogate.settings import setting


@dataclass(frozen=True)
class GpsSettings:
    port: str = setting("/dev/ttyAMA0", doc="serial device of the LEA-6S")
    baud: int = setting(
        9600,
        unit="baud",
        doc="UART speed (the receiver's default is 9600)",
        choices=STANDARD_BAUDS,
    )
    rate_hz: float = setting(
        1.0, unit="Hz", doc="navigation rate set through UBX CFG-RATE", min=0.1, max=5.0
    )
