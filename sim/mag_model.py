"""Magnetometer model: the Earth's field, the car's iron, disturbances and dropouts.

m_sensor = S (C R^T (B_earth + d(t))) + h + noise
- B_earth: the local field in NED (scenario `place.field_ned_gauss`).
- d(t): external disturbances in the world frame (trams, bridges, parked trucks), each a
  seeded direction times a smooth sin^2 bump of its duration.
- R: body to NED; C: mounting (sensor from car axes).
- S, h: the car's soft iron (symmetric, near identity, seeded) and hard iron (gauss, seeded).
- noise: density over the samples' noise bandwidth, as for the IMU.
Dropouts: windows in which the magnetometer gives nothing (NaN rows, None from a source).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gyrogate.sim.scenario import MagSettings, WindowSettings

_KIND_DURATION_S = {"tram": (8.0, 20.0), "bridge": (3.0, 8.0), "truck": (2.0, 6.0)}
DISTURBED_GAUSS = 0.01  # a disturbance larger than this counts as "disturbed" in the truth


@dataclass(frozen=True)
class MagEvent:
    kind: str
    t_s: float
    duration_s: float
    amplitude_gauss: float
    direction_ned: tuple[float, float, float]


def _unit(rng: np.random.Generator) -> tuple[float, float, float]:
    v = rng.standard_normal(3)
    v /= np.linalg.norm(v)
    return (float(v[0]), float(v[1]), float(v[2]))


def in_windows(t_s: np.ndarray, windows: list[WindowSettings]) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    out = np.zeros(t.shape, dtype=bool)
    for w in windows:
        out |= (t >= w.t_s) & (t < w.t_s + w.duration_s)
    return out


def in_windows_one(t_s: float, windows: list[WindowSettings]) -> bool:
    return any(w.t_s <= t_s < w.t_s + w.duration_s for w in windows)


class MagModel:
    def __init__(
        self,
        settings: MagSettings,
        field_ned_gauss: list[float],
        duration_s: float,
        rng: np.random.Generator,
    ) -> None:
        self.settings = settings
        self.field_ned_gauss = np.asarray(field_ned_gauss, dtype=float)
        self.hard_iron_gauss = (
            rng.choice([-1.0, 1.0], 3) * rng.uniform(0.5, 1.0, 3) * settings.hard_iron_gauss
        )
        a = rng.uniform(-1.0, 1.0, (3, 3)) * settings.soft_iron
        self.soft_iron = np.eye(3) + 0.5 * (a + a.T)
        events = [
            MagEvent(e.kind, e.t_s, e.duration_s, e.amplitude_gauss, _unit(rng))
            for e in settings.events
        ]
        n_random = int(rng.poisson(settings.events_per_hour * duration_s / 3600.0))
        lo, hi = settings.event_gauss
        for _ in range(n_random):
            kind = str(rng.choice(list(_KIND_DURATION_S)))
            events.append(
                MagEvent(
                    kind,
                    float(rng.uniform(10.0, max(10.0, duration_s - 10.0))),
                    float(rng.uniform(*_KIND_DURATION_S[kind])),
                    float(rng.uniform(lo, hi)),
                    _unit(rng),
                )
            )
        self.events = sorted(events, key=lambda e: e.t_s)

    @property
    def declination_deg(self) -> float:
        return math.degrees(math.atan2(self.field_ned_gauss[1], self.field_ned_gauss[0]))

    @property
    def dip_deg(self) -> float:
        n, e, d = self.field_ned_gauss
        return math.degrees(math.atan2(d, math.hypot(n, e)))

    def disturbance_ned(self, t_s: np.ndarray) -> np.ndarray:
        """Sum of the external disturbances (N, 3) gauss in NED."""
        t = np.asarray(t_s, dtype=float)
        out = np.zeros((len(t), 3))
        for e in self.events:
            u = (t - e.t_s) / e.duration_s
            inside = (u > 0.0) & (u < 1.0)
            if inside.any():
                bump = np.sin(np.pi * u[inside]) ** 2 * e.amplitude_gauss
                out[inside] += bump[:, None] * np.asarray(e.direction_ned)
        return out

    def measured_deterministic(
        self, t_s: np.ndarray, dcm: np.ndarray, mounting: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(field in sensor axes without noise (N, 3), disturbed flag (N,))."""
        dist = self.disturbance_ned(t_s)
        total = self.field_ned_gauss + dist
        body = np.einsum("nji,nj->ni", dcm, total)
        sensor = body @ mounting.T @ self.soft_iron.T + self.hard_iron_gauss
        return sensor, np.linalg.norm(dist, axis=1) > DISTURBED_GAUSS

    def lost(self, t_s: np.ndarray) -> np.ndarray:
        return in_windows(t_s, self.settings.dropouts)

    def lost_one(self, t_s: float) -> bool:
        return in_windows_one(t_s, self.settings.dropouts)

    def noise_sigma_gauss(self, bandwidth_hz: float | np.ndarray) -> np.ndarray:
        return self.settings.noise_density_mgauss_rthz * 1e-3 * np.sqrt(bandwidth_hz)
