"""Opening the real SPI bus: the only place `spidev` is imported, so everything else runs on any
machine (the emulator in `gyrogate.sim.adis16405` stands in for what this returns)."""

from __future__ import annotations

import os
from typing import Any

from gyrogate.errors import GyrogateError

SPI_MODE = 3  # CPOL=1, CPHA=1
DEFAULT_SPEED_HZ = 1_000_000  # within both the normal (2 MHz) and burst (1 MHz) limits


class SpiBusError(GyrogateError, RuntimeError):
    """The SPI bus cannot be opened (no spidev module, no device node, no permission)."""


def bus_name(bus: int, device: int) -> str:
    return f"/dev/spidev{bus}.{device}"


def open_spidev(bus: int = 0, device: int = 0, speed_hz: int = DEFAULT_SPEED_HZ) -> Any:
    """Open `/dev/spidev<bus>.<device>` in SPI mode 3, MSB first, 8-bit words.

    `speed_hz` (Hz, default 1 MHz) becomes `max_speed_hz`, the clock used when a transfer does
    not name its own. Raises SpiBusError with what to do when spidev or the node is missing.
    """
    node = bus_name(bus, device)
    try:
        import spidev  # the real bus exists only on the board
    except ImportError as exc:
        raise SpiBusError(
            f"cannot open {node}: the spidev module is not installed "
            "(pip install 'gyrogate[board]' on the board)"
        ) from exc
    if not os.path.exists(node):
        raise SpiBusError(
            f"cannot open {node}: no such device node (enable SPI, e.g. dtparam=spi=on on a "
            "Raspberry Pi, and check the bus and chip-select numbers)"
        )
    spi = spidev.SpiDev()
    try:
        spi.open(bus, device)
    except OSError as exc:
        raise SpiBusError(f"cannot open {node}: {exc.strerror or exc}") from exc
    spi.mode = SPI_MODE
    spi.max_speed_hz = int(speed_hz)
    spi.bits_per_word = 8
    spi.lsbfirst = False
    return spi
