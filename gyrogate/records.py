"""Record types shared across layers (drivers, estimator, storage, uplink, fleet)."""

from __future__ import annotations

from dataclasses import dataclass

HEADING_RECORD_VERSION = 1


@dataclass(frozen=True, slots=True)
class GpsFix:
    """One GPS navigation epoch, in the units of DESIGN.md.

    `t_unix_s` is the receiver's UTC time of the fix (Unix seconds); `valid` False means the
    receiver reported no fix (position fields may then be NaN).
    """

    t_unix_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    speed_mps: float
    course_deg: float
    valid: bool
    hdop: float = float("nan")
    num_sats: int = 0
