"""The receiver's view of the sky and the quality of its solution, from NMEA. Pure code.

GSV lists the satellites in view over several sentences (four each); GSA names those used
in the solution and gives PDOP, HDOP and VDOP; GGA the geoid separation (altitude above the
WGS-84 ellipsoid minus altitude above mean sea level). `SkyTracker.push` takes the decoded
sentences in arrival order and keeps the latest complete picture as a `GpsSky`: a GSV group
replaces the satellite list only once all its sentences have arrived in order, so a lost
sentence leaves the previous list in place rather than half a sky.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

from gyrogate.drivers.gps.nmea import Gga, Gsa, Gsv, NmeaDelta, Satellite


@dataclass(frozen=True, slots=True)
class SkySatellite:
    prn: int
    elevation_deg: float
    azimuth_deg: float
    snr_dbhz: float  # NaN when in view but not tracked
    used: bool


@dataclass(frozen=True, slots=True)
class GpsSky:
    """The satellites in view and the DOPs of the latest solution (NaN when unknown)."""

    satellites: tuple[SkySatellite, ...] = ()
    pdop: float = math.nan
    hdop: float = math.nan
    vdop: float = math.nan
    geoid_sep_m: float = math.nan

    @property
    def used(self) -> int:
        return sum(s.used for s in self.satellites)


class SkyTracker:
    def __init__(self) -> None:
        self.sky = GpsSky()
        self._used: frozenset[int] = frozenset()
        self._group: list[Satellite | SkySatellite] = []
        self._next_msg = 1

    def push(self, delta: NmeaDelta) -> None:
        if isinstance(delta, Gsa):
            self._used = frozenset(delta.prns) if delta.fix_type >= 2 else frozenset()
            self.sky = replace(
                self.sky,
                satellites=self._marked(self.sky.satellites),
                pdop=delta.pdop,
                hdop=delta.hdop,
                vdop=delta.vdop,
            )
        elif isinstance(delta, Gga):
            self.sky = replace(self.sky, geoid_sep_m=delta.geoid_sep_m)
        elif isinstance(delta, Gsv):
            self._gsv(delta)

    def _marked(self, sats: Sequence[Satellite | SkySatellite]) -> tuple[SkySatellite, ...]:
        return tuple(
            SkySatellite(s.prn, s.elevation_deg, s.azimuth_deg, s.snr_dbhz, s.prn in self._used)
            for s in sats
        )

    def _gsv(self, gsv: Gsv) -> None:
        if gsv.msg_num == 1:
            self._group, self._next_msg = [], 1
        if gsv.msg_num != self._next_msg:
            self._group, self._next_msg = [], 1  # a sentence went missing: wait for the next group
            return
        self._group.extend(gsv.satellites)
        self._next_msg += 1
        if gsv.msg_num == gsv.num_messages:
            self.sky = replace(self.sky, satellites=self._marked(self._group))
            self._group, self._next_msg = [], 1
