"""The Earth's field where and when the car is: the World Magnetic Model (via pygeomag).

Each WMM release is valid for five years; the release covering the date is used, and dates
past the newest release use the newest (its secular variation extrapolates; NOAA publishes
the next model before the old one expires).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

# (first year, coefficients file inside pygeomag); the newest last.
_MODELS = (
    (2010.0, "wmm/WMM_2010.COF"),
    (2015.0, "wmm/WMM_2015v2.COF"),
    (2020.0, "wmm/WMM_2020.COF"),
    (2025.0, "wmm/WMM_2025.COF"),
)


@dataclass(frozen=True, slots=True)
class EarthField:
    declination_deg: float  # east positive: true heading = magnetic heading + declination
    dip_deg: float  # inclination, positive down
    total_gauss: float
    horizontal_gauss: float
    model: str


def decimal_year(t_unix_s: float) -> float:
    t = datetime.fromtimestamp(t_unix_s, tz=UTC)
    start = datetime(t.year, 1, 1, tzinfo=UTC)
    end = datetime(t.year + 1, 1, 1, tzinfo=UTC)
    return t.year + (t - start).total_seconds() / (end - start).total_seconds()


@functools.lru_cache(maxsize=4)
def _geomag(coefficients_file: str) -> Any:  # a pygeomag.GeoMag
    from pygeomag import GeoMag

    return GeoMag(coefficients_file=coefficients_file)


def earth_field(lat_deg: float, lon_deg: float, alt_m: float, t_unix_s: float) -> EarthField:
    """The WMM field at a position (WGS-84 degrees, metres above the ellipsoid) and time."""
    if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
        raise ValueError(f"position {lat_deg}, {lon_deg} is not on the Earth")
    year = decimal_year(t_unix_s)
    eligible = [m for m in _MODELS if m[0] <= year] or [_MODELS[0]]
    _, cof = eligible[-1]
    result = _geomag(cof).calculate(
        glat=lat_deg,
        glon=lon_deg,
        alt=alt_m / 1000.0,
        time=year,
        allow_date_outside_lifespan=True,
    )
    nt_to_gauss = 1e-5
    return EarthField(
        declination_deg=float(result.d),
        dip_deg=float(result.i),
        total_gauss=float(result.f) * nt_to_gauss,
        horizontal_gauss=float(result.h) * nt_to_gauss,
        model=cof.rsplit("/", 1)[-1].removesuffix(".COF"),
    )
