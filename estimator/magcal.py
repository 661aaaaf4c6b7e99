"""Magnetometer hard- and soft-iron calibration: m_cal = S (m - h).

Two fits, chosen by what the data can support:
- `ellipsoid` (3-D): the general quadric x'Ax + b'x = 1 through the samples; needs the field
  seen from many attitudes (a sensor turned by hand, a calibration tumble).
- `horizontal` (2-D): an ellipse through (mx, my); what a car driving circles on level
  ground supports. The z offset and the vertical soft iron are not observable then and stay
  as measured (S's z row and column are those of the identity).
A fit is refused, with the reason, when the samples are too few, cover too few headings, or
do not lie on an ellipse.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

MIN_SAMPLES = 100
SECTORS = 12  # 30-degree heading sectors for the coverage check
MIN_SECTORS_2D = 9  # at least 270 degrees of heading
MIN_SPREAD_3D = 0.25  # smallest / largest principal spread of the samples for a 3-D fit
MAX_RESIDUAL_PERCENT = 10.0
MIN_EXTENT_FRACTION = 0.1  # largest principal spread of the samples / mean field magnitude


class CalibrationRefused(ValueError):
    """The data cannot support a fit: the message says why and what to do."""


@dataclass
class MagCalibration:
    """`hard_iron_gauss` h (3,), `soft_iron` S (3, 3): m_cal = S (m - h). `radius_gauss`: the
    field magnitude calibrated samples have (horizontal magnitude for a 2-D fit)."""

    method: str
    hard_iron_gauss: list[float]
    soft_iron: list[list[float]]
    radius_gauss: float
    samples: int
    residual_percent: float  # RMS of |m_cal| about radius_gauss, % of it
    sectors_covered: int  # of SECTORS, around the fitted centre
    spread_ratio: float  # smallest / largest principal spread of the raw samples
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def apply(self, mag_gauss: np.ndarray) -> np.ndarray:
        out: np.ndarray = (np.asarray(mag_gauss) - np.asarray(self.hard_iron_gauss)) @ np.asarray(
            self.soft_iron
        ).T
        return out


def _finite(mag_gauss: np.ndarray) -> np.ndarray:
    m = np.asarray(mag_gauss, dtype=float)
    if m.ndim != 2 or m.shape[1] != 3:
        raise CalibrationRefused(f"expected (N, 3) magnetometer samples, got shape {m.shape}")
    finite: np.ndarray = m[np.isfinite(m).all(axis=1)]
    return finite


def _spread_ratio(m: np.ndarray) -> float:
    sv = np.linalg.svd(m - m.mean(axis=0), compute_uv=False)
    return float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0


def _sectors(xy: np.ndarray, centre: np.ndarray) -> int:
    ang = np.arctan2(xy[:, 1] - centre[1], xy[:, 0] - centre[0])
    idx = ((ang + np.pi) / (2 * np.pi) * SECTORS).astype(int) % SECTORS
    counts = np.bincount(idx, minlength=SECTORS)
    # A sector counts when it holds a fair share, not a stray sample or two.
    return int((counts >= max(3, len(xy) // (SECTORS * 20))).sum())


def _sqrtm_spd(a: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(a)
    root: np.ndarray = v @ np.diag(np.sqrt(w)) @ v.T
    return root


def fit_ellipsoid(mag_gauss: np.ndarray) -> MagCalibration:
    m = _finite(mag_gauss)
    if len(m) < MIN_SAMPLES:
        raise CalibrationRefused(f"only {len(m)} magnetometer samples, need {MIN_SAMPLES}")
    scale = float(np.abs(m).max()) or 1.0
    x, y, z = (m / scale).T  # conditioned: the quadric's terms stay near unity
    design = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, x, y, z])
    p = np.linalg.lstsq(design, np.ones(len(m)), rcond=None)[0]
    a = np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])
    b = p[6:9]
    try:
        centre = -0.5 * np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        raise CalibrationRefused("the samples do not determine an ellipsoid") from None
    k = 1.0 + centre @ a @ centre
    shape = a / k
    if not np.all(np.linalg.eigvalsh(shape) > 0):
        raise CalibrationRefused("the samples do not lie on an ellipsoid (fit is not closed)")
    radius = float(np.linalg.det(shape) ** (-1.0 / 6.0))  # geometric mean of the semi-axes
    soft = radius * _sqrtm_spd(shape)
    hard = centre * scale
    cal = (m - hard) @ soft.T
    residual = float(np.sqrt(np.mean((np.linalg.norm(cal, axis=1) - radius * scale) ** 2)))
    return MagCalibration(
        method="ellipsoid",
        hard_iron_gauss=hard.tolist(),
        soft_iron=soft.tolist(),
        radius_gauss=radius * scale,
        samples=len(m),
        residual_percent=100.0 * residual / (radius * scale),
        sectors_covered=_sectors(m[:, :2], hard[:2]),
        spread_ratio=_spread_ratio(m),
    )


def fit_horizontal(mag_gauss: np.ndarray) -> MagCalibration:
    m = _finite(mag_gauss)
    if len(m) < MIN_SAMPLES:
        raise CalibrationRefused(f"only {len(m)} magnetometer samples, need {MIN_SAMPLES}")
    scale = float(np.abs(m[:, :2]).max()) or 1.0
    x, y = (m[:, :2] / scale).T
    design = np.column_stack([x * x, x * y, y * y, x, y])
    a, b, c, d, e = np.linalg.lstsq(design, np.ones(len(m)), rcond=None)[0]
    q = np.array([[a, b / 2], [b / 2, c]])
    try:
        centre = np.linalg.solve(2 * q, -np.array([d, e]))
    except np.linalg.LinAlgError:
        raise CalibrationRefused("the horizontal samples do not determine an ellipse") from None
    k = 1.0 + centre @ q @ centre
    shape = q / k
    if not np.all(np.linalg.eigvalsh(shape) > 0):
        raise CalibrationRefused("the horizontal samples do not lie on an ellipse")
    radius = float(np.linalg.det(shape) ** (-0.25))
    soft2 = radius * _sqrtm_spd(shape)
    hard = np.array([centre[0] * scale, centre[1] * scale, 0.0])
    soft = np.eye(3)
    soft[:2, :2] = soft2
    cal = (m - hard) @ soft.T
    r_h = np.hypot(cal[:, 0], cal[:, 1])
    residual = float(np.sqrt(np.mean((r_h - radius * scale) ** 2)))
    return MagCalibration(
        method="horizontal",
        hard_iron_gauss=hard.tolist(),
        soft_iron=soft.tolist(),
        radius_gauss=radius * scale,
        samples=len(m),
        residual_percent=100.0 * residual / (radius * scale),
        sectors_covered=_sectors(m[:, :2], hard[:2]),
        spread_ratio=_spread_ratio(m),
        notes=["z offset and vertical soft iron not observable from level circles: left as is"],
    )


def calibrate(mag_gauss: np.ndarray, method: str = "auto") -> MagCalibration:
    """Fit with `method` ("auto", "ellipsoid" or "horizontal"); CalibrationRefused with the
    reason when the data cannot support it. "auto" takes the 3-D fit when the samples span
    enough attitudes, else the horizontal one."""
    m = _finite(mag_gauss)
    if len(m) < MIN_SAMPLES:
        raise CalibrationRefused(
            f"only {len(m)} usable magnetometer samples (need {MIN_SAMPLES}): record longer"
        )
    extent = np.linalg.svd(m - m.mean(axis=0), compute_uv=False)[0] / np.sqrt(len(m))
    level = float(np.linalg.norm(m, axis=1).mean())
    if extent < MIN_EXTENT_FRACTION * level:
        raise CalibrationRefused(
            f"the field barely changes across the recording (spread {extent:.4f} gauss of "
            f"{level:.4f}): the drive covers too little heading, drive full circles"
        )
    spread = _spread_ratio(m)
    if method == "auto":
        if spread >= MIN_SPREAD_3D:
            try:
                return calibrate(m, "ellipsoid")
            except CalibrationRefused as exc:
                try:
                    return calibrate(m, "horizontal")
                except CalibrationRefused as exc2:
                    raise CalibrationRefused(f"3-D: {exc}; horizontal: {exc2}") from None
        method = "horizontal"
    if method == "ellipsoid":
        if spread < MIN_SPREAD_3D:
            raise CalibrationRefused(
                f"the samples span too few attitudes for a 3-D fit (spread ratio {spread:.2f}, "
                f"need {MIN_SPREAD_3D}): use the horizontal fit or turn the sensor through "
                "more orientations"
            )
        cal = fit_ellipsoid(m)
    elif method == "horizontal":
        cal = fit_horizontal(m)
        if cal.sectors_covered < MIN_SECTORS_2D:
            raise CalibrationRefused(
                f"the drive covers {cal.sectors_covered * 360 // SECTORS} deg of heading, "
                f"need {MIN_SECTORS_2D * 360 // SECTORS}: drive full circles"
            )
    else:
        raise ValueError(f"unknown calibration method {method!r}")
    if cal.residual_percent > MAX_RESIDUAL_PERCENT:
        raise CalibrationRefused(
            f"the {cal.method} fit leaves {cal.residual_percent:.1f} % residual "
            f"(limit {MAX_RESIDUAL_PERCENT:.0f} %): the field was disturbed during the recording"
        )
    return cal
