"""ADIS16405 IMU over SPI: register codecs, the device driver and the bus opener."""

from .bus import SpiBusError, open_spidev
from .codec import (
    BurstBlock,
    BurstValues,
    DiagStatus,
    decode_burst,
    decode_burst_block,
    decode_diag,
)
from .device import (
    DEFAULT_CONFIG,
    Adis16405,
    Adis16405Error,
    Config,
    Frame,
    ProbeError,
    SelfTestResult,
    Stats,
)
from .mounting import Mounting

__all__ = [
    "DEFAULT_CONFIG",
    "Adis16405",
    "Adis16405Error",
    "BurstBlock",
    "BurstValues",
    "Config",
    "DiagStatus",
    "Frame",
    "Mounting",
    "ProbeError",
    "SelfTestResult",
    "SpiBusError",
    "Stats",
    "decode_burst",
    "decode_burst_block",
    "decode_diag",
    "open_spidev",
]
