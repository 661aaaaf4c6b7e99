"""Small Kalman-filter steps shared by the fused estimator's heading and tilt filters."""

from __future__ import annotations

import numpy as np


def predict(p: np.ndarray, phi: np.ndarray, q_diag: np.ndarray) -> np.ndarray:
    """Covariance through one step: Phi P Phi^T + diag(q)."""
    out: np.ndarray = phi @ p @ phi.T
    out.flat[:: len(out) + 1] += q_diag
    return out


def scalar_update(
    x: np.ndarray, p: np.ndarray, h: np.ndarray, innov: float, r: float, gate_sigma: float
) -> tuple[bool, float]:
    """One scalar measurement, in place. Returns (accepted, innovation variance).

    Innovations beyond `gate_sigma` standard deviations of the innovation are rejected.
    """
    ph = p @ h
    s = float(h @ ph) + r
    if not within_gate(innov, s, gate_sigma):
        return False, s
    k = ph / s
    x += k * innov
    p -= k[:, None] * ph[None, :]  # np.outer's own product, without its argument handling
    # Keep P symmetric against rounding over hours of updates.
    p += p.T
    p *= 0.5
    return True, s


def within_gate(innov: float, innov_var: float, gate_sigma: float) -> bool:
    """An innovation within `gate_sigma` standard deviations (innov_var: its variance)."""
    return innov * innov <= gate_sigma * gate_sigma * innov_var
