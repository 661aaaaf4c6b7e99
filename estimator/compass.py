"""Tilt-compensated compass: heading, field norm and dip angle from a body-frame magnetometer.

Frames and angles (docs/design.md "Interfaces"): body FRD (x forward, y right, z down),
navigation frame NED, ZYX Euler angles (yaw psi, then pitch theta, then roll phi), so that a
body vector is m_b = R_x(phi)^T R_y(theta)^T R_z(psi)^T m_n. Undoing roll and pitch gives the
field in the level frame (x forward and horizontal, z down):

    X_H = mx cos(theta) + my sin(theta) sin(phi) + mz sin(theta) cos(phi)
    Y_H = my cos(phi) - mz sin(phi)
    Z_H = -mx sin(theta) + my cos(theta) sin(phi) + mz cos(theta) cos(phi)

and since the level frame is the NED frame turned by psi, X_H = B_h cos(psi), Y_H = -B_h sin(psi)
with B_h the horizontal field: magnetic heading psi_m = atan2(-Y_H, X_H), clockwise from
magnetic north. True heading = psi_m + declination (east positive).

What the seed paper prints as its eq. (2) (after Microchip AN996) is

    X_H = M_X cos(phi) + M_Y sin(phi) sin(theta) - M_Z cos(theta) sin(phi)
    Y_H = M_Y cos(theta) + M_Z sin(theta)
    phi_0 = arctg(Y_H / M_H),           "where phi - pitch, theta - roll"

which is the same compensation written with the two symbols swapped against the usual
convention (phi is pitch there, theta roll, and phi is reused for the heading phi_0 and for the
integrated angles of eq. (1)), with the M_Z signs of AN996's z-up sensor axes, and with a typo:
the heading divides Y_H by X_H, not by "M_H" (nothing called M_H is defined). A plain arctan of
the ratio also loses the quadrant; atan2 keeps it, and the minus sign on Y_H makes the heading
clockwise for a y-right body axis. The formulas above are the standard FRD form and are what
this module computes.

All functions are vectorised: `mag_gauss` is (..., 3), the angles broadcast against (...).
Rows with a NaN component (magnetometer lost) give NaN.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def level_field(
    mag_gauss: ArrayLike, pitch_deg: ArrayLike, roll_deg: ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X_H, Y_H, Z_H) in gauss: the body field rotated into the level frame (x forward
    horizontal, y right horizontal, z down)."""
    m = np.asarray(mag_gauss, dtype=float)
    mx, my, mz = m[..., 0], m[..., 1], m[..., 2]
    th = np.deg2rad(np.asarray(pitch_deg, dtype=float))
    ph = np.deg2rad(np.asarray(roll_deg, dtype=float))
    st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
    xh = mx * ct + my * st * sp + mz * st * cp
    yh = my * cp - mz * sp
    zh = -mx * st + my * ct * sp + mz * ct * cp
    return xh, yh, zh


def compass_heading_deg(
    mag_gauss: ArrayLike,
    pitch_deg: ArrayLike,
    roll_deg: ArrayLike,
    declination_deg: float = 0.0,
) -> np.ndarray:
    """Tilt-compensated heading in [0, 360), clockwise from true north.

    mag_gauss: (..., 3) body-frame field (any unit: only its direction matters);
    pitch_deg, roll_deg: the attitude (ZYX Euler, FRD), broadcast against (...);
    declination_deg: east positive, added to the magnetic heading.
    """
    xh, yh, _ = level_field(mag_gauss, pitch_deg, roll_deg)
    psi = np.rad2deg(np.arctan2(-yh, xh)) + declination_deg
    psi = np.mod(psi, 360.0)
    return np.where(psi >= 360.0, 0.0, psi)


def field_norm_dip(
    mag_gauss: ArrayLike, pitch_deg: ArrayLike, roll_deg: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """(field magnitude in the input unit, dip angle in degrees positive down) of each row.

    The norm needs no attitude; the dip (inclination) is the angle of the field below the
    horizontal, so it uses pitch and roll. Both are what magnetic-disturbance detection
    compares against the expected local field (about 0.48 gauss and +59 deg in Sofia).
    """
    xh, yh, zh = level_field(mag_gauss, pitch_deg, roll_deg)
    norm = np.sqrt(xh * xh + yh * yh + zh * zh)
    dip = np.rad2deg(np.arctan2(zh, np.hypot(xh, yh)))
    return norm, dip


def magnetic_heading_rad(
    mx: float,
    my: float,
    mz: float,
    sin_roll: float,
    cos_roll: float,
    sin_pitch: float,
    cos_pitch: float,
) -> float:
    """Scalar magnetic heading in radians, (-pi, pi], for per-sample loops that already hold
    the sines and cosines of the attitude (no numpy overhead). Same formula as above."""
    xh = mx * cos_pitch + (my * sin_roll + mz * cos_roll) * sin_pitch
    yh = my * cos_roll - mz * sin_roll
    return math.atan2(-yh, xh)


def apply_mag_calibration(
    mag_gauss: ArrayLike, hard_iron_gauss: ArrayLike, soft_iron: ArrayLike
) -> np.ndarray:
    """Calibrated field m_cal = S @ (m - h) for each row.

    hard_iron_gauss: (3,) offset h, gauss; soft_iron: (3, 3) matrix S (identity = none).
    NaN rows stay NaN.
    """
    m = np.asarray(mag_gauss, dtype=float)
    h = np.asarray(hard_iron_gauss, dtype=float).reshape(3)
    s = np.asarray(soft_iron, dtype=float).reshape(3, 3)
    out: np.ndarray = (m - h) @ s.T
    return out
