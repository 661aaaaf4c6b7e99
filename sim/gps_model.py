"""GPS receiver model: what a u-blox 6 reports at each navigation epoch.

- The solution is `latency_s` old: position and velocity are the truth at t - latency.
- Position error: a slow Gauss-Markov process per axis (`position_sigma_m`, `position_tau_s`:
  multipath and atmosphere) plus white noise.
- Velocity: the true ground velocity (the course includes the car's side slip in turns) plus
  white noise per axis; speed and course come from that vector, so the course error grows as
  `velocity_sigma / speed` and is meaningless below ~1 m/s.
- No fix inside the outage windows (tunnels) and seeded short no-fix periods (urban
  canyons): `valid` False, NaN position, speed and course.
- What a receiver in town adds (scenario keys, off by default): multipath bursts (the velocity
  turned by a seeded 10-40 deg for 2-8 s, a smooth bump in time, so the course is off by tens of
  degrees for seconds), latency jitter (each fix's age varies by up to +- `latency_jitter_s`),
  a course bias at low speed (`low_speed_course_bias_deg` at 2 m/s and below, falling as
  1/speed^2 above: 0.2 deg at 10 m/s for 5 deg), and a
  stalled solution (the last fix repeated as new for 1-4 s). Their random draws come from a
  generator of their own, so a scenario without them is the same drive as before they existed.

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
        s = settings
        self._town = (
            s.multipath_per_hour > 0
            or s.latency_jitter_s > 0
            or s.low_speed_course_bias_deg > 0
            or s.stale_per_hour > 0
        )
        self._rng_town = np.random.default_rng(rng.integers(2**62)) if self._town else None
        self._course_bias_sign = (
            float(self._rng_town.choice([-1.0, 1.0])) if self._rng_town is not None else 0.0
        )
        # Current multipath burst (start s, duration s, peak deg) and stale episode (end s).
        self._burst: tuple[float, float, float] | None = None
        self._stale_until = -math.inf
        self._last_fix: GpsFix | None = None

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
            self._last_fix = None
            return GpsFix(t_unix, nan, nan, nan, nan, nan, False, 99.99, 0)
        latency = s.latency_s
        turn_deg = 0.0
        if self._rng_town is not None:
            u = self._rng_town.random(4)
            if self._last_fix is not None and t_s < self._stale_until:
                # A stalled solution: the last fix again, stamped now.
                last = self._last_fix
                return GpsFix(
                    t_unix,
                    last.lat_deg,
                    last.lon_deg,
                    last.alt_m,
                    last.speed_mps,
                    last.course_deg,
                    True,
                    last.hdop,
                    last.num_sats,
                )
            if u[0] < s.stale_per_hour * dt / 3600.0:
                lo, hi = s.stale_s
                self._stale_until = t_s + lo + (hi - lo) * float(u[1])
            latency = max(0.0, latency + s.latency_jitter_s * (2.0 * float(u[2]) - 1.0))
            turn_deg = self._multipath_deg(t_s, dt, float(u[3]))
        row = self._truth.row(max(0.0, t_s - latency))
        lat, lon, alt, vn, ve = (float(row[c]) for c in self._cols)
        north = float(self._err_m[0] + s.position_white_m * n[2])
        east = float(self._err_m[1] + s.position_white_m * n[3])
        speed = math.hypot(vn, ve)
        if s.low_speed_course_bias_deg > 0 and speed > 0.1:
            turn_deg += (
                self._course_bias_sign * s.low_speed_course_bias_deg * (2.0 / max(speed, 2.0)) ** 2
            )
        if turn_deg:
            c, sn = math.cos(math.radians(turn_deg)), math.sin(math.radians(turn_deg))
            vn, ve = c * vn - sn * ve, sn * vn + c * ve
        vn += s.velocity_sigma_mps * float(n[4])
        ve += s.velocity_sigma_mps * float(n[5])
        fix = GpsFix(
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
        self._last_fix = fix
        return fix

    def _multipath_deg(self, t_s: float, dt: float, u: float) -> float:
        """The course error of the multipath burst under way at t_s (0 outside bursts); a new
        burst starts as a Poisson process at `multipath_per_hour`."""
        s = self.settings
        if self._burst is not None and t_s >= self._burst[0] + self._burst[1]:
            self._burst = None
        if self._burst is None and u < s.multipath_per_hour * dt / 3600.0:
            assert self._rng_town is not None
            d_lo, d_hi = s.multipath_s
            a_lo, a_hi = s.multipath_course_deg
            v = self._rng_town.random(3)
            sign = 1.0 if v[2] < 0.5 else -1.0
            self._burst = (t_s, d_lo + (d_hi - d_lo) * v[0], sign * (a_lo + (a_hi - a_lo) * v[1]))
        if self._burst is None:
            return 0.0
        start, length, peak = self._burst
        return peak * math.sin(math.pi * (t_s - start) / length) ** 2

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
