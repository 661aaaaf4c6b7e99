"""UBX-NAV messages of the u-blox 6 into `GpsFix`es: the receiver in binary mode. Pure code.

A receiver left in binary mode (gpsd switches NMEA off and asks for NAV-SOL, NAV-DOP,
NAV-TIMEGPS, NAV-SVINFO) still gives fixes: `NavEpochAssembler.push` takes the NAV frames in
arrival order. The messages of one navigation epoch share their iTOW; a frame with another
iTOW ends the epoch, and `flush()` ends it when the line has gone quiet. Of one epoch:

- NAV-POSLLH gives latitude, longitude and height above mean sea level; without it NAV-SOL's
  ECEF position is converted (WGS-84), its height above the ellipsoid made MSL with the
  geoid separation last seen (POSLLH's height - hMSL, or `geoid_sep_m` from the NMEA GGA);
  unknown, the altitude stays NaN.
- NAV-VELNED gives speed and course; without it NAV-SOL's ECEF velocity.
- NAV-SOL gives the fix type (2D/3D valid, with gpsFixOK) and the satellites used; NAV-DOP
  the HDOP. Time: NAV-TIMEUTC when valid, else the GPS week and iTOW (NAV-SOL, NAV-TIMEGPS)
  minus the leap seconds (NAV-TIMEGPS's, or 18 until it has told).

Malformed frames (wrong length) are counted in `malformed` and skipped.
"""

from __future__ import annotations

import calendar
import math
import struct
from dataclasses import dataclass, field

from gyrogate.drivers.gps.ubx import UbxFrame
from gyrogate.records import GpsFix

CLASS_NAV = 0x01
ID_POSLLH = 0x02
ID_DOP = 0x04
ID_SOL = 0x06
ID_VELNED = 0x12
ID_TIMEGPS = 0x20
ID_TIMEUTC = 0x21

GPS_EPOCH_UNIX_S = 315_964_800
DEFAULT_LEAP_S = 18
_WEEK_S = 604_800
_WGS84_A_M = 6_378_137.0
_WGS84_E2 = 6.694_379_990_14e-3
_LENGTHS = {ID_POSLLH: 28, ID_DOP: 18, ID_SOL: 52, ID_VELNED: 36, ID_TIMEGPS: 16, ID_TIMEUTC: 20}


def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """WGS-84 latitude, longitude (deg) and height above the ellipsoid (m) of an ECEF point."""
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - _WGS84_E2))
    height = 0.0
    for _ in range(6):  # converges to well below a millimetre
        n = _WGS84_A_M / math.sqrt(1.0 - _WGS84_E2 * math.sin(lat) ** 2)
        height = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1.0 - _WGS84_E2 * n / (n + height)))
    return math.degrees(lat), math.degrees(lon), height


def ecef_velocity_to_ned(
    lat_deg: float, lon_deg: float, vx: float, vy: float, vz: float
) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    north = -sl * co * vx - sl * so * vy + cl * vz
    east = -so * vx + co * vy
    down = -cl * co * vx - cl * so * vy - sl * vz
    return north, east, down


@dataclass(slots=True)
class _Epoch:
    itow_ms: int
    parts: dict[int, bytes] = field(default_factory=dict)


class NavEpochAssembler:
    def __init__(self) -> None:
        self.geoid_sep_m = math.nan
        self.leap_s = DEFAULT_LEAP_S
        self.malformed = 0
        self._epoch: _Epoch | None = None

    def push(self, frame: UbxFrame) -> list[GpsFix]:
        """Add one NAV frame; returns the fix of the epoch it ends (if any)."""
        if frame.msg_class != CLASS_NAV or frame.msg_id not in _LENGTHS:
            return []
        p = frame.payload
        if len(p) != _LENGTHS[frame.msg_id]:
            self.malformed += 1
            return []
        itow_ms = struct.unpack_from("<I", p)[0]
        out: list[GpsFix] = []
        if self._epoch is not None and self._epoch.itow_ms != itow_ms:
            fix = self.flush()
            if fix is not None:
                out.append(fix)
        if self._epoch is None:
            self._epoch = _Epoch(itow_ms)
        self._epoch.parts[frame.msg_id] = bytes(p)
        return out

    def flush(self) -> GpsFix | None:
        """End the current epoch: its fix, or None without a position message."""
        epoch, self._epoch = self._epoch, None
        if epoch is None or not ({ID_POSLLH, ID_SOL} & epoch.parts.keys()):
            return None
        return self._fix(epoch)

    def _fix(self, epoch: _Epoch) -> GpsFix:
        parts = epoch.parts
        nan = math.nan
        lat = lon = alt = speed = course = hdop = nan
        valid, num_sats = True, 0
        week: int | None = None
        ftow_ns = 0
        sol = struct.unpack("<IihBB3iI3iIHBBI", parts[ID_SOL]) if ID_SOL in parts else None
        posllh = struct.unpack("<I2i2i2I", parts[ID_POSLLH]) if ID_POSLLH in parts else None
        if ID_TIMEGPS in parts:
            _, ftow_ns, week_gps, leap_s, flags, _ = struct.unpack("<IihbBI", parts[ID_TIMEGPS])
            if flags & 0x04:
                self.leap_s = leap_s
            if flags & 0x03 == 0x03:
                week = week_gps
        if sol is not None:
            gps_fix, flags = sol[3], sol[4]
            valid = bool(flags & 0x01) and gps_fix in (2, 3, 4)
            num_sats = sol[15]
            if flags & 0x0C == 0x0C:  # week and time of week known
                week, ftow_ns = sol[2], sol[1]
        if posllh is not None:
            lon, lat = posllh[1] * 1e-7, posllh[2] * 1e-7
            self.geoid_sep_m = (posllh[3] - posllh[4]) / 1000.0
            alt = posllh[4] / 1000.0
        elif sol is not None:
            lat, lon, height = ecef_to_geodetic(*(v / 100.0 for v in sol[5:8]))
            alt = height - self.geoid_sep_m if sol[3] in (3, 4) else nan
        if ID_VELNED in parts:
            velned = struct.unpack("<I3i2IiII", parts[ID_VELNED])
            speed, course = velned[5] / 100.0, (velned[6] * 1e-5) % 360.0
        elif sol is not None:
            north, east, _ = ecef_velocity_to_ned(lat, lon, *(v / 100.0 for v in sol[9:12]))
            speed = math.hypot(north, east)
            course = math.degrees(math.atan2(east, north)) % 360.0
        if ID_DOP in parts:
            hdop = struct.unpack("<I7H", parts[ID_DOP])[5] / 100.0
        if not valid:
            lat = lon = alt = speed = course = nan
        t_unix_s = self._time(epoch, parts, week, ftow_ns)
        return GpsFix(t_unix_s, lat, lon, alt, speed, course, valid, hdop, num_sats)

    def _time(
        self, epoch: _Epoch, parts: dict[int, bytes], week: int | None, ftow_ns: int
    ) -> float:
        if ID_TIMEUTC in parts:
            _, _, nano, year, month, day, hour, minute, sec, flags = struct.unpack(
                "<IIiHBBBBBB", parts[ID_TIMEUTC]
            )
            if flags & 0x04:
                whole = calendar.timegm((year, month, day, hour, minute, sec, 0, 0, 0))
                return float(whole + nano * 1e-9)
        if week is None:
            return math.nan
        gps_s = week * _WEEK_S + epoch.itow_ms / 1000.0 + ftow_ns * 1e-9
        return GPS_EPOCH_UNIX_S + gps_s - self.leap_s
