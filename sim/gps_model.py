"""GPS receiver model: what a u-blox 6 reports at each navigation epoch.

- The solution is `latency_s` old: position and velocity are the truth at t - latency.
- Position error: a slow Gauss-Markov process per axis (`position_sigma_m`, `position_tau_s`:
  multipath and atmosphere) plus white noise.
- Velocity: the true ground velocity (the course includes the car's side slip in turns) plus
  white noise per axis; speed and course come from that vector, so the course error grows as
  `velocity_sigma / speed` and is meaningless below ~1 m/s.
- No fix inside the outage windows (tunnels) and seeded short no-fix periods (urban
  canyons): `valid` False, NaN position, speed and course.

The model is sequential (state advanced by the time since the last epoch), so the streaming
source and the drive writer are the same code called at the same epochs.
"""

from __future__ import annotations

import math

import numpy as np

from gyrogate.records import GpsFix, GpsSeries
from gyrogate.sim.grid import GridTable
from gyrogate.sim.mag_model import in_windows_one
from gyrogate.sim.scenario import GpsSettings, WindowSettings

TRUTH_COLUMNS = ["lat_deg", "lon_deg", "alt_m", "v_north_mps", "v_east_mps"]


def no_fix_windows(
    settings: GpsSettings, duration_s: float, rng: np.random.Generator
) -> list[WindowSettings]:
    """The scenario's outages plus the seeded short no-fix periods, sorted by start."""
    windows = list(settings.outages)
    n = int(rng.poisson(settings.no_fix_per_hour * duration_s / 3600.0))
    lo, hi = settings.no_fix_s
    for _ in range(n):
        windows.append(
            WindowSettings(t_s=float(rng.uniform(0.0, duration_s)), duration_s=rng.uniform(lo, hi))
        )
    return sorted(windows, key=lambda w: w.t_s)


class GpsModel:
    """A `gyrogate.sim.source.GpsSource`: `fix(t_s)` at non-decreasing times."""

    def __init__(
        self,
        settings: GpsSettings,
        truth: GridTable,
        deg_per_m: tuple[float, float],
        rng: np.random.Generator,
        outages: list[WindowSettings] | None = None,
    ) -> None:
        self.settings = settings
        self.outages = list(settings.outages) if outages is None else outages
        self._truth = truth
        self._cols = [truth.index[c] for c in TRUTH_COLUMNS]
        self._deg_per_m = deg_per_m
        self._rng = rng
        self._err_m = rng.standard_normal(2) * settings.position_sigma_m
        self._t_last: float | None = None

    def fix_times(self, duration_s: float) -> np.ndarray:
        """The receiver's epochs over a drive: multiples of the fix period."""
        period = 1.0 / self.settings.rate_hz
        return np.arange(math.floor(duration_s / period + 1e-9) + 1) * period

    def fix(self, t_s: float) -> GpsFix:
        s = self.settings
        dt = 0.0 if self._t_last is None else max(0.0, t_s - self._t_last)
        self._t_last = t_s
        n = self._rng.standard_normal(6)
        phi = math.exp(-dt / s.position_tau_s)
        self._err_m = phi * self._err_m + s.position_sigma_m * math.sqrt(1 - phi * phi) * n[:2]
        t_unix = s.t0_unix_s + t_s
        if in_windows_one(t_s, self.outages):
            nan = float("nan")
            return GpsFix(t_unix, nan, nan, nan, nan, nan, False, 99.99, 0)
        row = self._truth.row(max(0.0, t_s - s.latency_s))
        lat, lon, alt, vn, ve = (float(row[c]) for c in self._cols)
        north = float(self._err_m[0] + s.position_white_m * n[2])
        east = float(self._err_m[1] + s.position_white_m * n[3])
        vn += s.velocity_sigma_mps * float(n[4])
        ve += s.velocity_sigma_mps * float(n[5])
        return GpsFix(
            t_unix_s=t_unix,
            lat_deg=float(lat + north * self._deg_per_m[0]),
            lon_deg=float(lon + east * self._deg_per_m[1]),
            alt_m=alt,
            speed_mps=float(math.hypot(vn, ve)),
            course_deg=float(math.degrees(math.atan2(ve, vn)) % 360.0),
            valid=True,
            hdop=s.hdop,
            num_sats=s.num_sats,
        )

    def series(self, times_s: np.ndarray) -> GpsSeries:
        fixes = [self.fix(float(t)) for t in times_s]
        return GpsSeries(
            t_s=np.asarray(times_s, dtype=float),
            lat_deg=np.array([f.lat_deg for f in fixes]),
            lon_deg=np.array([f.lon_deg for f in fixes]),
            speed_mps=np.array([f.speed_mps for f in fixes]),
            cog_deg=np.array([f.course_deg for f in fixes]),
            valid=np.array([f.valid for f in fixes], dtype=bool),
        )
