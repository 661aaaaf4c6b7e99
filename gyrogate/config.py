"""The gateway's configuration: every key, its unit and its default, in one place.

Later subsystems add their own section here; `gyrogate config check FILE` and the example
configuration are derived from these classes (gyrogate.settings.describe).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from gyrogate.daemon.record_policy import RecordPolicySettings
from gyrogate.daemon.settings import DaemonSettings
from gyrogate.drivers.adis16405.mounting import Mounting
from gyrogate.drivers.gps.ubx import STANDARD_BAUDS
from gyrogate.fleet.settings import FleetSettings
from gyrogate.gpsd_settings import GpsdSettings
from gyrogate.magcal_file import mag_calibration_problem
from gyrogate.settings import checked_by, section, setting
from gyrogate.uplink.settings import UplinkSettings
from gyrogate.vehicle_id import vehicle_id_problem


@dataclass(frozen=True)
class VehicleSettings:
    # The fleet applies the same rule (bad_vehicle): a bad id would lose every record.
    id: str = setting(
        "car-001",
        doc="vehicle identifier used in records and MQTT topics",
        check=checked_by(vehicle_id_problem),
    )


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


@dataclass(frozen=True)
class EstimatorSettings:
    method: Literal["raw", "static", "paper", "fused"] = setting(
        "fused", doc="heading estimation method"
    )
    declination_deg: float | None = setting(
        None,
        unit="deg",
        doc="magnetic declination, east positive; unset: from the World Magnetic Model",
        min=-180.0,
        max=180.0,
    )
    mag_cal_file: str | None = setting(
        None,
        doc="hard/soft-iron calibration JSON from `gyrogate calibrate mag`; unset: none",
        check=checked_by(mag_calibration_problem),
    )


@dataclass(frozen=True)
class StorageSettings:
    data_dir: str = setting("/var/lib/gyrogate", doc="where the database and state live")
    max_bytes: int = setting(
        2_000_000_000, unit="bytes", doc="retention bound for the database", min=1_000_000
    )


@dataclass(frozen=True)
class LogSettings:
    level: Literal["debug", "info", "warning", "error"] = setting("info", doc="log level")


@dataclass(frozen=True)
class GatewaySettings:
    vehicle: VehicleSettings = section(VehicleSettings)
    imu: ImuSettings = section(ImuSettings)
    gps: GpsSettings = section(GpsSettings)
    estimator: EstimatorSettings = section(EstimatorSettings)
    storage: StorageSettings = section(StorageSettings)
    log: LogSettings = section(LogSettings)
    daemon: DaemonSettings = section(DaemonSettings)
    records: RecordPolicySettings = section(RecordPolicySettings)
    uplink: UplinkSettings = section(UplinkSettings)
    fleet: FleetSettings = section(FleetSettings)
    gpsd: GpsdSettings = section(GpsdSettings)
