"""Angle arithmetic in degrees: wrapping, wrapped differences, circular mean and median.

Headings live in [0, 360) at every interface; differences between two angles live in
[-180, 180). All functions accept scalars or arrays (numpy broadcasting) and return a float for
scalar input, an ndarray otherwise. NaN propagates through `wrap360`, `wrap180` and
`angle_diff_deg`; the circular statistics ignore NaN.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def _out(x: np.ndarray) -> float | np.ndarray:
    return float(x) if x.ndim == 0 else x


def wrap360(angle_deg: ArrayLike) -> float | np.ndarray:
    """Angle(s) wrapped to [0, 360)."""
    a = np.mod(np.asarray(angle_deg, dtype=float), 360.0)
    # np.mod of a tiny negative number rounds to exactly 360.0; fold it back onto 0.
    a = np.where(a >= 360.0, 0.0, a)
    return _out(a)


def wrap180(angle_deg: ArrayLike) -> float | np.ndarray:
    """Angle(s) wrapped to [-180, 180)."""
    a = np.mod(np.asarray(angle_deg, dtype=float) + 180.0, 360.0)
    a = np.where(a >= 360.0, 0.0, a) - 180.0
    return _out(a)


def angle_diff_deg(a_deg: ArrayLike, b_deg: ArrayLike) -> float | np.ndarray:
    """The shortest signed rotation from b to a, a - b wrapped to [-180, 180)."""
    return wrap180(np.asarray(a_deg, dtype=float) - np.asarray(b_deg, dtype=float))


def unwrap_deg(angle_deg: ArrayLike) -> np.ndarray:
    """A continuous version of a wrapped angle sequence (steps of more than 180 deg are
    taken as wraps). NaN entries stay NaN and do not break the continuity of the rest."""
    a = np.asarray(angle_deg, dtype=float)
    out = np.full(a.shape, np.nan)
    ok = ~np.isnan(a)
    if ok.any():
        out[ok] = np.rad2deg(np.unwrap(np.deg2rad(a[ok])))
    return out


def wrap180_scalar(angle_deg: float) -> float:
    """`wrap180` for one Python float, for per-sample loops (no numpy overhead)."""
    a = math.fmod(angle_deg + 180.0, 360.0)
    if a < 0.0:
        a += 360.0
    if a >= 360.0:
        a = 0.0
    return a - 180.0


def wrap360_scalar(angle_deg: float) -> float:
    """`wrap360` for one Python float, for per-sample loops (no numpy overhead)."""
    a = math.fmod(angle_deg, 360.0)
    if a < 0.0:
        a += 360.0
    if a >= 360.0:
        a = 0.0
    return a


def circular_mean_deg(angle_deg: ArrayLike, weights: ArrayLike | None = None) -> float:
    """Mean direction in [0, 360) of the angles (NaN ignored); NaN when nothing is left or
    the resultant vector vanishes (directions cancel out)."""
    a = np.asarray(angle_deg, dtype=float).ravel()
    w = np.ones_like(a) if weights is None else np.asarray(weights, dtype=float).ravel()
    ok = ~np.isnan(a) & ~np.isnan(w)
    if not ok.any():
        return float("nan")
    r = np.deg2rad(a[ok])
    s = float(np.sum(w[ok] * np.sin(r)))
    c = float(np.sum(w[ok] * np.cos(r)))
    if math.hypot(s, c) < 1e-12 * max(1.0, float(np.sum(np.abs(w[ok])))):
        return float("nan")
    return wrap360_scalar(math.degrees(math.atan2(s, c)))


def circular_median_deg(angle_deg: ArrayLike) -> float:
    """Median direction in [0, 360) of the angles (NaN ignored; NaN when none are left).

    Computed as the ordinary median of the angles unrolled around their circular mean, which
    is the circular median whenever the angles lie within a half circle of the mean (any
    offset or error distribution worth a median). Falls back to the raw median of wrapped
    values when the mean is undefined.
    """
    a = np.asarray(angle_deg, dtype=float).ravel()
    a = a[~np.isnan(a)]
    if a.size == 0:
        return float("nan")
    centre = circular_mean_deg(a)
    if math.isnan(centre):
        return float(wrap360(np.median(a)))
    return float(wrap360(centre + np.median(wrap180(a - centre))))
