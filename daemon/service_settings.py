"""What the service runs with: the sections of the configuration the daemon reads.

The configuration file is composed above the daemon (gyrogate/app/config.py
`GatewaySettings`, with the fleet server's section beside these); the daemon names only the
sections it reads, each declared beside its own code, so that it never imports the
composition. `GatewaySettings` is a `ServiceSettings`; so is any frozen settings dataclass
with these sections (a reload compares two of the same class, gyrogate.settings.apply_live).
"""

from __future__ import annotations

from typing import Protocol

from gyrogate.daemon.record_policy import RecordPolicySettings
from gyrogate.daemon.settings import DaemonSettings
from gyrogate.drivers.adis16405.settings import ImuSettings
from gyrogate.drivers.gps.settings import GpsSettings
from gyrogate.estimator.events import EventSettings
from gyrogate.estimator.settings import EstimatorSettings
from gyrogate.gpsd.settings import GpsdSettings
from gyrogate.log import LogSettings
from gyrogate.storage.edr import EdrSettings
from gyrogate.storage.settings import StorageSettings
from gyrogate.uplink.settings import UplinkSettings
from gyrogate.vehicle_id import VehicleSettings


class ServiceSettings(Protocol):
    """The sections the daemon reads (read-only: the settings are frozen)."""

    @property
    def vehicle(self) -> VehicleSettings: ...
    @property
    def imu(self) -> ImuSettings: ...
    @property
    def gps(self) -> GpsSettings: ...
    @property
    def estimator(self) -> EstimatorSettings: ...
    @property
    def storage(self) -> StorageSettings: ...
    @property
    def log(self) -> LogSettings: ...
    @property
    def daemon(self) -> DaemonSettings: ...
    @property
    def records(self) -> RecordPolicySettings: ...
    @property
    def uplink(self) -> UplinkSettings: ...
    @property
    def gpsd(self) -> GpsdSettings: ...
    @property
    def events(self) -> EventSettings: ...
    @property
    def edr(self) -> EdrSettings: ...
