"""The [estimator] section: which method, declination, magnetometer calibration."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from gyrogate.magcal_file import mag_calibration_problem
from gyrogate.settings import checked_by, setting


@dataclass(frozen=True)
class EstimatorSettings:
    method: Literal["raw", "static", "paper", "fused"] = setting(
        "fused", doc="heading estimation method"
    )
    declination_deg: float | None = setting(
        None,
        unit="deg",
        doc="magnetic declination, east positive; unset: from the World Magnetic Model",
        min=-180.0,
        max=180.0,
    )
    mag_cal_file: str | None = setting(
        None,
        doc="hard/soft-iron calibration JSON from `gyrogate calibrate mag`; unset: none",
        check=checked_by(mag_calibration_problem),
    )
