"""Record types shared across layers (drivers, estimator, storage, uplink, fleet)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import numpy as np

from gyrogate.floats import nan_if_none, none_if_nan

HEADING_RECORD_VERSION = 1


@dataclass(frozen=True, slots=True)
class GpsFix:
    """One GPS navigation epoch, in the units of docs/design.md "Interfaces".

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


@dataclass(frozen=True, slots=True)
class HeadingRecord:
    """One heading record (docs/design.md "Interfaces", version 1).

    `t_unix_s` is UTC Unix seconds; on the wire it is ISO-8601 (`t`). `seq` is assigned by the
    store when the record is saved (None before); `(vehicle, seq)` is unique and survives
    restarts. NaN fields (no fix, no estimate) travel as JSON null.
    """

    vehicle: str
    t_unix_s: float
    lat_deg: float
    lon_deg: float
    speed_mps: float
    cog_deg: float
    heading_deg: float
    heading_sigma_deg: float
    pitch_deg: float
    roll_deg: float
    gyro_bias_dps: tuple[float, float, float]
    mag_ok: bool
    gps_ok: bool
    method: str
    seq: int | None = None
    v: int = HEADING_RECORD_VERSION

    @property
    def key(self) -> tuple[str, int]:
        if self.seq is None:
            raise ValueError("record has no seq yet")
        return (self.vehicle, self.seq)

    def to_wire(self) -> dict:
        """The JSON object of docs/design.md "Interfaces" (keys and units as specified there)."""
        # Whole milliseconds, rounded (isoformat alone would truncate).
        ms = round(self.t_unix_s * 1000.0)
        t = datetime.fromtimestamp(ms // 1000, tz=UTC) + timedelta(milliseconds=ms % 1000)
        return {
            "v": self.v,
            "vehicle": self.vehicle,
            "seq": self.seq,
            "t": t.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            "lat": none_if_nan(self.lat_deg),
            "lon": none_if_nan(self.lon_deg),
            "speed_mps": none_if_nan(self.speed_mps),
            "cog_deg": none_if_nan(self.cog_deg),
            "heading_deg": none_if_nan(self.heading_deg),
            "heading_sigma_deg": none_if_nan(self.heading_sigma_deg),
            "pitch_deg": none_if_nan(self.pitch_deg),
            "roll_deg": none_if_nan(self.roll_deg),
            "gyro_bias_dps": [none_if_nan(b) for b in self.gyro_bias_dps],
            "mag_ok": self.mag_ok,
            "gps_ok": self.gps_ok,
            "method": self.method,
        }

    @classmethod
    def from_wire(cls, obj: dict) -> HeadingRecord:
        t = datetime.fromisoformat(obj["t"].replace("Z", "+00:00"))
        bias = obj["gyro_bias_dps"]
        return cls(
            vehicle=obj["vehicle"],
            seq=obj.get("seq"),
            t_unix_s=t.timestamp(),
            lat_deg=nan_if_none(obj["lat"]),
            lon_deg=nan_if_none(obj["lon"]),
            speed_mps=nan_if_none(obj["speed_mps"]),
            cog_deg=nan_if_none(obj["cog_deg"]),
            heading_deg=nan_if_none(obj["heading_deg"]),
            heading_sigma_deg=nan_if_none(obj["heading_sigma_deg"]),
            pitch_deg=nan_if_none(obj["pitch_deg"]),
            roll_deg=nan_if_none(obj["roll_deg"]),
            gyro_bias_dps=(
                nan_if_none(bias[0]),
                nan_if_none(bias[1]),
                nan_if_none(bias[2]),
            ),
            mag_ok=bool(obj["mag_ok"]),
            gps_ok=bool(obj["gps_ok"]),
            method=str(obj["method"]),
            v=int(obj.get("v", HEADING_RECORD_VERSION)),
        )
