"""Record types shared across layers (drivers, estimator, storage, uplink, fleet)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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


@dataclass(slots=True)
class ImuSeries:
    """IMU samples in the car's FRD frame: deg/s, g, gauss; time in seconds.

    `mag_gauss` rows of NaN mean the magnetometer was lost for that sample.
    Shapes: t_s (N,), the others (N, 3), all float64.
    """

    t_s: np.ndarray
    gyro_dps: np.ndarray
    accel_g: np.ndarray
    mag_gauss: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    def slice(self, start: int, stop: int) -> ImuSeries:
        return ImuSeries(
            self.t_s[start:stop],
            self.gyro_dps[start:stop],
            self.accel_g[start:stop],
            self.mag_gauss[start:stop],
        )


@dataclass(slots=True)
class GpsSeries:
    """GPS fixes, one row each: seconds, degrees, m/s, degrees true; `valid` False = no fix."""

    t_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    speed_mps: np.ndarray
    cog_deg: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    def between(self, t_start_s: float, t_stop_s: float) -> GpsSeries:
        """Fixes with t_start_s <= t < t_stop_s."""
        lo, hi = np.searchsorted(self.t_s, [t_start_s, t_stop_s], side="left")
        return GpsSeries(
            self.t_s[lo:hi],
            self.lat_deg[lo:hi],
            self.lon_deg[lo:hi],
            self.speed_mps[lo:hi],
            self.cog_deg[lo:hi],
            self.valid[lo:hi],
        )

    @classmethod
    def empty(cls) -> GpsSeries:
        z = np.zeros(0)
        return cls(z, z, z, z, z, np.zeros(0, dtype=bool))


@dataclass(slots=True)
class HeadingSeries:
    """Estimator output per IMU sample: heading clockwise from true north in [0, 360),
    pitch and roll in degrees, gyro bias estimate (N, 3) in deg/s, heading 1-sigma in degrees
    (NaN where a method gives none)."""

    t_s: np.ndarray
    heading_deg: np.ndarray
    pitch_deg: np.ndarray
    roll_deg: np.ndarray
    bias_dps: np.ndarray
    heading_sigma_deg: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    @classmethod
    def concatenate(cls, parts: list[HeadingSeries]) -> HeadingSeries:
        return cls(
            *(
                np.concatenate([getattr(p, name) for p in parts])
                for name in (
                    "t_s",
                    "heading_deg",
                    "pitch_deg",
                    "roll_deg",
                    "bias_dps",
                    "heading_sigma_deg",
                )
            )
        )
