"""The gateway's configuration: the sections every subsystem declares, composed.

Each subsystem declares its own section beside its code (drivers/adis16405/settings.py,
drivers/gps/settings.py, estimator/settings.py, storage/settings.py, gyrogate/log.py,
daemon/settings.py, uplink/settings.py, fleet/settings.py, gpsd/settings.py, the vehicle's
identity in gyrogate/vehicle_id.py). GatewaySettings has every section the daemon reads
(gyrogate.daemon.service_settings.ServiceSettings) and the fleet server's beside them.
`gyrogate config check FILE` and the example configuration are derived from these classes
(gyrogate.settings.describe).
"""

from __future__ import annotations

from dataclasses import dataclass

from gyrogate.daemon.record_policy import RecordPolicySettings
from gyrogate.daemon.settings import DaemonSettings
from gyrogate.drivers.adis16405.settings import ImuSettings
from gyrogate.drivers.gps.settings import GpsSettings
from gyrogate.estimator.events import EventSettings
from gyrogate.estimator.settings import EstimatorSettings
from gyrogate.fleet.settings import FleetSettings
from gyrogate.gpsd.settings import GpsdSettings
from gyrogate.log import LogSettings
from gyrogate.settings import section
from gyrogate.storage.edr import EdrSettings
from gyrogate.storage.settings import StorageSettings
from gyrogate.uplink.settings import UplinkSettings
from gyrogate.vehicle_id import VehicleSettings

__all__ = ["GatewaySettings", "VehicleSettings"]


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
    events: EventSettings = section(EventSettings)
    edr: EdrSettings = section(EdrSettings)
