"""Declination: one parser for `--declination DEG|wmm` and the WMM's estimator context.

The daemon (EstimatorRunner) and `gyrogate replay` take the declination the same way: a
number of degrees east positive in -180..180, or `wmm`, the World Magnetic Model's at a
valid fix (with the model's field norm and dip for the estimator's disturbance checks).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING, Final, Literal

from gyrogate.errors import UsageError
from gyrogate.estimator.api import EstimatorContext
from gyrogate.log import get_logger

if TYPE_CHECKING:
    from gyrogate.estimator.declination import EarthField
    from gyrogate.records import GpsSeries

log = get_logger("gyrogate.declination")

UNIX_2000_S = 946_684_800.0
WMM: Final = "wmm"


def parse_declination(text: str, option: str = "--declination") -> float | Literal["wmm"]:
    """`wmm`, or a finite number of degrees in -180..180; UsageError (exit 2) otherwise."""
    if text.strip().lower() == WMM:
        return WMM
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{option} {text!r}: a number of degrees or wmm") from None
    if not math.isfinite(value):
        raise UsageError(f"{option} {text!r}: a number of degrees or wmm")
    if not -180.0 <= value <= 180.0:
        raise UsageError(f"{option} {value}: outside -180..180 degrees")
    return value


def wmm_context(
    context: EstimatorContext, lat_deg: float, lon_deg: float, alt_m: float, t_unix_s: float
) -> tuple[EstimatorContext, EarthField]:
    """`context` with the WMM's declination there and then, and the field norm and dip
    where the context has none; with the model's field (declination, dip, model name)."""
    from gyrogate.estimator.declination import earth_field

    f = earth_field(lat_deg, lon_deg, alt_m, t_unix_s)
    out = replace(
        context,
        declination_deg=f.declination_deg,
        mag_field_gauss=context.mag_field_gauss or f.total_gauss,
        mag_dip_deg=context.mag_dip_deg if context.mag_dip_deg is not None else f.dip_deg,
    )
    return out, f


def replay_context(declination: str | None, gps: GpsSeries) -> EstimatorContext:
    """The estimator context for `--declination DEG|wmm` (None: unknown); `wmm` at the
    first valid fix of `gps`, whose times must be UTC Unix seconds."""
    import numpy as np

    if declination is None:
        return EstimatorContext(declination_deg=None)
    value = parse_declination(declination)
    if not isinstance(value, str):  # a number of degrees, not WMM
        return EstimatorContext(declination_deg=value)
    valid = np.flatnonzero(gps.valid & np.isfinite(gps.lat_deg) & np.isfinite(gps.lon_deg))
    if len(valid) == 0:
        raise UsageError("--declination wmm needs a valid GPS fix in --gps")
    i = int(valid[0])
    if gps.t_s[i] < UNIX_2000_S:
        raise UsageError(
            "--declination wmm needs gps.csv times in UTC Unix seconds (these start at "
            f"{gps.t_s[i]:.0f} s); give the declination in degrees instead"
        )
    context, f = wmm_context(
        EstimatorContext(), float(gps.lat_deg[i]), float(gps.lon_deg[i]), 0.0, float(gps.t_s[i])
    )
    log.info(
        "declination from the World Magnetic Model",
        model=f.model,
        declination_deg=round(f.declination_deg, 3),
        dip_deg=round(f.dip_deg, 2),
    )
    return context
