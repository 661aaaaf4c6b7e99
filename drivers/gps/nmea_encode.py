"""NMEA sentences from a `GpsFix`, in the field formats of the u-blox 6. Pure functions.

Time hhmmss.ss, latitude ddmm.mmmmm, longitude dddmm.mmmmm, speed in knots with 3 decimals,
course with 2, altitude and geoid separation with 1, HDOP with 2, satellites with 2 digits.
Without a fix the position fields are empty (`$GPRMC,<time>,V,,,,,,,<date>,,,N`,
`$GPGGA,<time>,,,,,0,00,99.99,,,,,,`). The GPS emulator writes these; the gpsd-compatible
output sends them to NMEA watchers.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

from gyrogate.drivers.gps.nmea import KNOT_MPS
from gyrogate.records import GpsFix

NO_FIX_DOP = 99.99


def time_fields(t_unix_s: float) -> tuple[str, str]:
    """(hhmmss.ss, ddmmyy) of a UTC time, rounded to the centisecond like the receiver."""
    centis = round(t_unix_s * 100.0)
    seconds, cc = divmod(centis, 100)
    moment = dt.datetime.fromtimestamp(seconds, tz=dt.UTC)
    return (
        f"{moment.hour:02d}{moment.minute:02d}{moment.second:02d}.{cc:02d}",
        f"{moment.day:02d}{moment.month:02d}{moment.year % 100:02d}",
    )


def coordinate_fields(deg: float, width: int, positive: str, negative: str) -> tuple[str, str]:
    """(d..dmm.mmmmm, hemisphere) with `width` digits of whole degrees."""
    hemisphere = positive if deg >= 0 else negative
    scaled = round(abs(deg) * 60.0 * 100000.0)  # 1e-5 minutes
    whole_deg, minutes_e5 = divmod(scaled, 60 * 100000)
    minutes, frac = divmod(minutes_e5, 100000)
    return f"{whole_deg:0{width}d}{minutes:02d}.{frac:05d}", hemisphere


def number_field(value: float, decimals: int) -> str:
    return "" if not math.isfinite(value) else f"{value:.{decimals}f}"


@dataclass(frozen=True, slots=True)
class FixFields:
    """The fields of a fix as they stand in the sentences ("" where the fix has none)."""

    tod: str
    date: str
    valid: bool
    lat: str = ""
    ns: str = ""
    lon: str = ""
    ew: str = ""
    knots: str = ""
    kmh: str = ""
    course: str = ""
    alt: str = ""


def fix_fields(fix: GpsFix, has_time: bool = True) -> FixFields:
    """has_time False: the receiver knows no time (cold start without a fix)."""
    has_time = has_time and math.isfinite(fix.t_unix_s)
    tod, date = time_fields(fix.t_unix_s) if has_time else ("", "")
    valid = fix.valid and math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)
    if not valid:
        return FixFields(tod, date, False)
    lat, ns = coordinate_fields(fix.lat_deg, 2, "N", "S")
    lon, ew = coordinate_fields(fix.lon_deg, 3, "E", "W")
    speed_kn = max(fix.speed_mps, 0.0) / KNOT_MPS if math.isfinite(fix.speed_mps) else math.nan
    course = (
        number_field(round(fix.course_deg % 360.0, 2) % 360.0, 2)
        if math.isfinite(fix.course_deg)
        else ""
    )
    return FixFields(
        tod,
        date,
        True,
        lat,
        ns,
        lon,
        ew,
        number_field(speed_kn, 3),
        number_field(speed_kn * KNOT_MPS * 3.6, 3),
        course,
        number_field(fix.alt_m, 1),
    )


def rmc_body(f: FixFields, talker: str = "GP") -> str:
    """The body (between '$' and '*') of the RMC sentence."""
    if not f.valid:
        return f"{talker}RMC,{f.tod},V,,,,,,,{f.date},,,N"
    return f"{talker}RMC,{f.tod},A,{f.lat},{f.ns},{f.lon},{f.ew},{f.knots},{f.course},{f.date},,,A"


def gga_body(
    f: FixFields, num_sats: int, hdop: float, geoid_sep_m: float, talker: str = "GP"
) -> str:
    """The body of the GGA sentence; the geoid separation only with an altitude."""
    if not f.valid:
        return f"{talker}GGA,{f.tod},,,,,0,00,{NO_FIX_DOP:.2f},,,,,,"
    sep = number_field(geoid_sep_m, 1) if f.alt else ""
    hdop_text = f"{hdop:.2f}" if math.isfinite(hdop) else ""
    return (
        f"{talker}GGA,{f.tod},{f.lat},{f.ns},{f.lon},{f.ew},1,{num_sats:02d},{hdop_text},"
        f"{f.alt},M,{sep},M,,"
    )
