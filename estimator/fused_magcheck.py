"""Magnetometer judgement for the fused estimator.

Two questions per averaged field sample: is it disturbed (field norm and dip angle against the
expected field, or a running reference learned from the drive when none is given), and how far
can the compass be trusted (its error, learned online from innovation statistics while GPS holds
the heading, plus what a norm off the expected one says of a disturbance still under the
tolerance). The second matters because a car's compass may be 1-2 deg off on one road and
10 deg in town; no fixed noise setting serves both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from gyrogate.estimator.fused_params import FusedParams
from gyrogate.floats import finite_or_none


def tilt_compensate(
    m: tuple[float, float, float], roll_deg: float, pitch_deg: float
) -> tuple[float, float, float]:
    """Magnetic heading (deg, clockwise from magnetic north), field norm and dip (deg, down +).

    FRD body, ZYX Euler angles: the field is rotated into the local level frame.
    """
    r = math.radians(roll_deg)
    p = math.radians(pitch_deg)
    sr, cr, sp, cp = math.sin(r), math.cos(r), math.sin(p), math.cos(p)
    mx, my, mz = m
    hx = mx * cp + my * sr * sp + mz * cr * sp
    hy = my * cr - mz * sr
    down = -mx * sp + my * sr * cp + mz * cr * cp
    heading = math.degrees(math.atan2(-hy, hx))
    norm = math.sqrt(mx * mx + my * my + mz * mz)
    dip = math.degrees(math.atan2(down, math.hypot(hx, hy)))
    return heading, norm, dip


class MagMonitor:
    """Disturbance detection and online reliability of the compass."""

    def __init__(
        self, params: FusedParams, field_gauss: float | None, dip_deg: float | None
    ) -> None:
        self.p = params
        self.field_given = field_gauss
        self.dip_given = dip_deg
        self.ref_norm = field_gauss if field_gauss is not None else math.nan
        self.ref_dip = dip_deg if dip_deg is not None else math.nan
        self.ref_age_s = 0.0
        self.err_var_deg2 = params.mag_sigma0_deg**2
        self.disturbed = 0
        self.accepted = 0
        self.gated = 0

    @property
    def sigma_deg(self) -> float:
        return math.sqrt(self.err_var_deg2)

    def check(self, norm: float, dip: float, dt_s: float) -> bool:
        """True if the field looks undisturbed; also learns the reference when none is given."""
        p = self.p
        if not math.isfinite(self.ref_norm) or not math.isfinite(self.ref_dip):
            self.ref_norm = norm if self.field_given is None else self.ref_norm
            self.ref_dip = dip if self.dip_given is None else self.ref_dip
            self.ref_age_s = 0.0
        norm_err = abs(norm / self.ref_norm - 1.0)
        dip_err = abs(dip - self.ref_dip)
        ok = norm_err <= p.mag_norm_tol and dip_err <= p.mag_dip_tol_deg
        learning = self.field_given is None or self.dip_given is None
        if learning and norm_err <= 3 * p.mag_norm_tol and dip_err <= 3 * p.mag_dip_tol_deg:
            # Fast at first (a running mean), then a slow exponential average.
            self.ref_age_s += dt_s
            alpha = min(1.0, dt_s / min(max(self.ref_age_s, 1e-9), p.mag_ref_time_s))
            if self.field_given is None:
                self.ref_norm += alpha * (norm - self.ref_norm)
            if self.dip_given is None:
                self.ref_dip += alpha * (dip - self.ref_dip)
        if learning and self.ref_age_s < p.mag_ref_warmup_s:
            ok = True
        if not ok:
            self.disturbed += 1
        return bool(ok)

    def norm_var_deg2(self, norm: float) -> float:
        """The compass error a field off the expected norm may carry (deg^2): a disturbance in
        any direction that changes the norm by a fraction f turns the heading by about
        f / cos(dip) rad, times mag_norm_err_weight."""
        p = self.p
        if p.mag_norm_err_weight <= 0.0:
            return 0.0
        f = abs(norm / self.ref_norm - 1.0)
        dip = min(abs(self.ref_dip), 80.0)
        e = p.mag_norm_err_weight * math.degrees(f / math.cos(math.radians(dip)))
        return e * e

    def judge(self, innov_deg: float, heading_var_deg2: float, dt_s: float) -> None:
        """Learn the compass error from an innovation taken while the heading is well known."""
        p = self.p
        cap = p.mag_sigma_max_deg
        e2 = min(innov_deg * innov_deg, cap * cap) - heading_var_deg2
        alpha = min(1.0, dt_s / p.mag_judge_time_s)
        v = self.err_var_deg2 + alpha * (e2 - self.err_var_deg2)
        self.err_var_deg2 = min(max(v, p.mag_sigma_min_deg**2), cap * cap)

    def get_state(self) -> dict[str, Any]:
        return {
            "ref_norm": finite_or_none(self.ref_norm),
            "ref_dip": finite_or_none(self.ref_dip),
            "ref_age_s": self.ref_age_s,
            "err_var_deg2": self.err_var_deg2,
            "disturbed": self.disturbed,
            "accepted": self.accepted,
            "gated": self.gated,
        }

    def set_state(self, s: Mapping[str, Any]) -> None:
        if self.field_given is None:
            self.ref_norm = math.nan if s["ref_norm"] is None else float(s["ref_norm"])
        if self.dip_given is None:
            self.ref_dip = math.nan if s["ref_dip"] is None else float(s["ref_dip"])
        self.ref_age_s = float(s["ref_age_s"])
        self.err_var_deg2 = float(s["err_var_deg2"])
        self.disturbed = int(s["disturbed"])
        self.accepted = int(s["accepted"])
        self.gated = int(s["gated"])
