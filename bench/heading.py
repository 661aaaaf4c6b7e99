"""Heading accuracy scores, the same for our methods and for the peers.

Against truth (simulated drives): the wrapped error at every IMU sample after the first
`skip_s` (10 s: every filter needs a moment to settle its initial attitude); RMS, maximum, and
the error at 5, 10, 30 and 60 minutes (None when the drive is shorter).

Against GPS course (real drives, no truth): the estimate interpolated to each GPS row with a
valid fix while faster than `min_speed_mps` (4 m/s: slower, the course from 1 Hz positions is
mostly noise), again after `skip_s`. A fixed offset between a method's heading and the course
(the sensor's mounting yaw, an unknown declination, side slip on average) is not heading
error the method can know about, so each method's own circular-median offset is removed before
RMS and max; the offset and the RMS without removing it are reported too.

Two protocols for every drive. `fed`: the GPS as recorded, scored over the whole drive (after
the common start below). `masked`: GPS fed with `masked_s` of every `period_s` masked out (no
fix), the first window starting `period_s - masked_s` after the first GPS row, and every method
scored only inside those windows (against truth, or against the unmasked course on a real
drive): there a GPS-aided method and a method that never sees GPS stand on the same ground.
On a real drive only `masked` is scored (scoring against the course a method is fed is
circular).

Every method of one drive is scored over the same window: from `skip_s` after the first GPS fix
faster than `start_speed_mps` (5 m/s: the GPS-aided peer has no magnetometer and starts there,
with the GPS course), or after the first sample when there is no such fix.

Where a method reports its own 1-sigma (`heading_sigma_deg`), the fraction of scored samples
with |error| <= 2 sigma and <= 3 sigma says whether an operator can trust it (a Gaussian error
gives 95.4 % and 99.7 %). The time to 1 deg is from the first sample of the drive (a cold
start, standstill included) to the first sample from which the error stays within 1 deg for
`hold_s`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gyrogate.estimator.angles import angle_diff_deg, circular_median_deg, unwrap_deg
from gyrogate.records import GpsSeries

CHECKPOINTS_MIN = (5, 10, 30, 60)
SKIP_S = 10.0
START_SPEED_MPS = 5.0


def scoring_start(
    t0_s: float, gps: GpsSeries, skip_s: float = SKIP_S, start_speed_mps: float = START_SPEED_MPS
) -> float:
    """Where every method of a drive starts being scored: skip_s after the first valid GPS fix
    faster than start_speed_mps with a course, never before skip_s after t0_s."""
    ok = gps.valid & np.isfinite(gps.cog_deg) & (np.nan_to_num(gps.speed_mps) > start_speed_mps)
    first = float(gps.t_s[np.argmax(ok)]) if ok.any() else t0_s
    return max(t0_s, first) + skip_s


@dataclass
class HeadingScore:
    """rms_deg, max_deg: error statistics (deg) over the scored samples. samples: how many.
    at_min: absolute error (deg) at each checkpoint minute, None past the end.
    offset_deg: the removed constant offset (course scoring only), rms_abs_deg: RMS with no
    offset removed (course scoring only). us_per_sample: cost, set by the runner."""

    rms_deg: float
    max_deg: float
    samples: int
    at_min: dict[int, float | None] = field(default_factory=dict)
    offset_deg: float | None = None
    rms_abs_deg: float | None = None
    us_per_sample: float | None = None
    within_2sigma: float | None = None
    within_3sigma: float | None = None
    t_to_1deg_s: float | None = None

    def as_json(self) -> dict[str, object]:
        out: dict[str, object] = {
            "rms_deg": _r(self.rms_deg),
            "max_deg": _r(self.max_deg),
            "us_per_sample": _r(self.us_per_sample),
            "samples": self.samples,
        }
        for minute, err in self.at_min.items():
            out[f"err_{minute}min_deg"] = _r(err)
        if self.offset_deg is not None:
            out["offset_deg"] = _r(self.offset_deg)
            out["rms_abs_deg"] = _r(self.rms_abs_deg)
        if self.within_2sigma is not None:
            out["within_2sigma"] = _r(self.within_2sigma, 4)
            out["within_3sigma"] = _r(self.within_3sigma, 4)
        if self.t_to_1deg_s is not None or self.offset_deg is None:
            out["t_to_1deg_s"] = _r(self.t_to_1deg_s, 1)
        return out


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def _stats(err: np.ndarray) -> tuple[float, float]:
    err = err[np.isfinite(err)]
    if err.size == 0:
        return float("nan"), float("nan")
    return float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err)))


def heading_at(t_s: np.ndarray, heading_deg: np.ndarray, t_query_s: np.ndarray) -> np.ndarray:
    """Heading interpolated (through its unwrapped form, so 359 -> 1 passes 0) at t_query_s."""
    ok = np.isfinite(heading_deg)
    if ok.sum() < 2:
        return np.full(np.shape(t_query_s), np.nan)
    u = unwrap_deg(heading_deg[ok])
    out = np.interp(t_query_s, t_s[ok], u, left=np.nan, right=np.nan)
    return np.mod(out, 360.0)


def sigma_coverage(
    err_deg: np.ndarray, sigma_deg: np.ndarray | None
) -> tuple[float | None, float | None]:
    """Fractions of samples with |err| <= 2 sigma and <= 3 sigma (None: no sigma reported).
    A sample whose error is known but whose sigma is not counts as outside."""
    if sigma_deg is None:
        return None, None
    sig = np.asarray(sigma_deg, dtype=float)
    err = np.asarray(err_deg, dtype=float)
    known = np.isfinite(err)
    if not np.isfinite(sig[known]).any():
        return None, None
    e, s = np.abs(err[known]), np.nan_to_num(sig[known], nan=-1.0)
    return float(np.mean(e <= 2.0 * s)), float(np.mean(e <= 3.0 * s))


def time_to_within(
    t_s: np.ndarray, err_deg: np.ndarray, limit_deg: float = 1.0, hold_s: float = 30.0
) -> float | None:
    """Seconds from t_s[0] to the first sample from which |err| stays <= limit_deg for hold_s
    (an unknown error counts as outside); None if it never does."""
    t = np.asarray(t_s, dtype=float)
    bad = ~(np.abs(np.asarray(err_deg, dtype=float)) <= limit_deg)
    # Time of the next bad sample at or after each sample (inf when there is none).
    nxt = np.where(bad, t, np.inf)
    nxt = np.minimum.accumulate(nxt[::-1])[::-1]
    ok = (nxt > t + hold_s) & (t + hold_s <= t[-1])
    if not ok.any():
        return None
    return float(t[int(np.argmax(ok))] - t[0])


def score_against_truth(
    t_s: np.ndarray,
    heading_deg: np.ndarray,
    truth_t_s: np.ndarray,
    truth_heading_deg: np.ndarray,
    skip_s: float = 10.0,
    sigma_deg: np.ndarray | None = None,
    t_from_s: float | None = None,
    within: np.ndarray | None = None,
) -> HeadingScore:
    """Error against a true heading. truth_* may be sampled at other times: it is
    interpolated to t_s. Scored from t_from_s (default: skip_s after the first sample), only
    where `within` (a mask over t_s) is True when given."""
    t = np.asarray(t_s, dtype=float)
    truth = (
        np.asarray(truth_heading_deg, dtype=float)
        if len(truth_t_s) == len(t) and np.array_equal(truth_t_s, t)
        else heading_at(np.asarray(truth_t_s), np.asarray(truth_heading_deg), t)
    )
    err = np.asarray(angle_diff_deg(heading_deg, truth), dtype=float)
    scored = t >= (t[0] + skip_s if t_from_s is None else t_from_s)
    if within is not None:
        scored &= within
    rms, mx = _stats(err[scored])
    cov2, cov3 = sigma_coverage(err[scored], None if sigma_deg is None else sigma_deg[scored])
    at_min: dict[int, float | None] = {}
    for minute in CHECKPOINTS_MIN:
        target = t[0] + 60.0 * minute
        if target > t[-1]:
            at_min[minute] = None
        else:
            i = int(np.searchsorted(t, target))
            at_min[minute] = float(abs(err[min(i, len(t) - 1)]))
    return HeadingScore(
        rms,
        mx,
        int(np.isfinite(err[scored]).sum()),
        at_min,
        within_2sigma=cov2,
        within_3sigma=cov3,
        t_to_1deg_s=time_to_within(t, err),
    )


def course_rows(
    gps: GpsSeries, min_speed_mps: float = 4.0, t_start_s: float | None = None
) -> np.ndarray:
    """Mask of GPS rows usable as a heading reference."""
    ok = gps.valid & np.isfinite(gps.cog_deg) & (np.nan_to_num(gps.speed_mps) > min_speed_mps)
    if t_start_s is not None:
        ok &= gps.t_s >= t_start_s
    return ok


def score_against_course(
    t_s: np.ndarray,
    heading_deg: np.ndarray,
    gps: GpsSeries,
    min_speed_mps: float = 4.0,
    skip_s: float = 10.0,
    within: np.ndarray | None = None,
    t_from_s: float | None = None,
) -> HeadingScore:
    """Error against GPS course after removing the method's circular-median offset.

    within: optional mask over gps rows (the masked-GPS windows) to restrict scoring to.
    t_from_s: score from here (default: skip_s after the first sample).
    """
    t = np.asarray(t_s, dtype=float)
    rows = course_rows(gps, min_speed_mps, t[0] + skip_s if t_from_s is None else t_from_s)
    if within is not None:
        rows &= within
    h = heading_at(t, np.asarray(heading_deg, dtype=float), gps.t_s[rows])
    err = np.asarray(angle_diff_deg(h, gps.cog_deg[rows]), dtype=float)
    offset = circular_median_deg(err)
    resid = np.asarray(angle_diff_deg(err, offset), dtype=float)
    rms, mx = _stats(resid)
    rms_abs, _ = _stats(err)
    return HeadingScore(
        rms,
        mx,
        int(np.isfinite(resid).sum()),
        {},
        offset_deg=float(np.asarray(angle_diff_deg(offset, 0.0))),
        rms_abs_deg=rms_abs,
    )


def mask_windows(
    gps: GpsSeries, period_s: float = 120.0, masked_s: float = 60.0
) -> list[tuple[float, float]]:
    """[start, stop) windows of `masked_s` in every `period_s`, each starting
    `period_s - masked_s` into its period, counted from the first GPS row."""
    if len(gps) == 0:
        return []
    t0 = float(gps.t_s[0])
    windows = []
    start = t0 + period_s - masked_s
    while start < gps.t_s[-1]:
        windows.append((start, start + masked_s))
        start += period_s
    return windows


def in_windows(t_s: np.ndarray, windows: list[tuple[float, float]]) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    inside = np.zeros(t.shape, dtype=bool)
    for a, b in windows:
        inside |= (t >= a) & (t < b)
    return inside


def masked_gps(gps: GpsSeries, windows: list[tuple[float, float]]) -> GpsSeries:
    """The GPS as fed under the masked protocol: rows inside the windows become no-fix rows
    (valid 0, position, speed and course NaN), as a receiver without a fix reports them."""
    inside = in_windows(gps.t_s, windows)
    nan = np.where(inside, np.nan, 1.0)
    return GpsSeries(
        t_s=gps.t_s.copy(),
        lat_deg=gps.lat_deg * nan,
        lon_deg=gps.lon_deg * nan,
        speed_mps=gps.speed_mps * nan,
        cog_deg=gps.cog_deg * nan,
        valid=gps.valid & ~inside,
    )
