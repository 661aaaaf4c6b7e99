"""What device emulators sample: the seam between the simulated world and the emulators.

The world (vehicle motion + sensor error models, `gyrogate.sim.world`) implements these
protocols; the emulators (`gyrogate.sim.adis16405`, `gyrogate.sim.gps`) consume them and
encode what they get into register words or NMEA sentences. Times are seconds of simulated
time (the emulator's clock), always non-decreasing between calls.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from gyrogate.records import GpsFix


@dataclass(frozen=True, slots=True)
class ImuReading:
    """What the ADIS16405's sensing elements output at one internal sample, in sensor axes,
    before quantization (the emulator quantizes to the LSB and saturates at 14 bits).

    `mag_gauss` None means the magnetometer gives nothing usable at this sample (a dropout).
    """

    gyro_dps: tuple[float, float, float]
    accel_g: tuple[float, float, float]
    mag_gauss: tuple[float, float, float] | None
    temp_c: float
    supply_v: float = 5.0


class ImuSource(Protocol):
    def sample(self, t_s: float) -> ImuReading:
        """The sensor output at simulated time `t_s`. Calls come with non-decreasing `t_s`
        (gaps allowed: the model advances its random processes over the gap)."""
        ...


class GpsSource(Protocol):
    def fix(self, t_s: float) -> GpsFix:
        """The receiver's navigation solution for the epoch at simulated time `t_s`
        (`valid` False during no-fix periods). Non-decreasing `t_s`."""
        ...


# Level, at rest, 25 C: the Earth's field at Sofia in a car pointing north (sensor = FRD).
SOFIA_FIELD_NED_GAUSS = (0.2409, 0.0182, 0.4101)


class RestingImu:
    """A level sensor at rest at 25 C pointing north, without noise: the emulator's default."""

    def __init__(self, temp_c: float = 25.0) -> None:
        self.temp_c = temp_c

    def sample(self, t_s: float) -> ImuReading:
        return ImuReading(
            gyro_dps=(0.0, 0.0, 0.0),
            accel_g=(0.0, 0.0, -1.0),
            mag_gauss=SOFIA_FIELD_NED_GAUSS,
            temp_c=self.temp_c,
        )


class ParkedGps:
    """A receiver with a fix, standing still in Sofia: the GPS emulator's default."""

    def __init__(self, t0_unix_s: float = 1_700_000_000.0) -> None:
        self.t0_unix_s = t0_unix_s

    def fix(self, t_s: float) -> GpsFix:
        return GpsFix(
            t_unix_s=self.t0_unix_s + t_s,
            lat_deg=42.6977,
            lon_deg=23.3219,
            alt_m=550.0,
            speed_mps=0.0,
            course_deg=0.0,
            valid=True,
            hdop=0.9,
            num_sats=9,
        )
