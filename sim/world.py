"""The simulated world: one scenario's true motion and its sensors' error models.

`World.from_scenario("paper10")` computes the drive once (motion on a 100 Hz grid) and the
deterministic part of every sensor output on the same grid; then
- `imu_source()` / `gps_source()` stream it to the device emulators (the `ImuSource` /
  `GpsSource` protocols of `gyrogate.sim.source`), sensor axes, unquantized;
- `gyrogate.sim.drive.generate_drive` samples it vectorized for a whole drive.
Both add the random parts from the same model objects, each from its own seeded stream, so
every run with the same scenario and seed is identical.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from gyrogate.sim.gps_model import GpsModel, no_fix_windows
from gyrogate.sim.grid import GridTable
from gyrogate.sim.imu_model import ImuModel
from gyrogate.sim.mag_model import MagModel
from gyrogate.sim.motion import GRID_HZ, Trajectory, deg_per_meter, generate_trajectory
from gyrogate.sim.scenario import Scenario, load_scenario
from gyrogate.sim.source import ImuReading

SENSOR_COLUMNS = [
    *(f"gyro_{a}" for a in "xyz"),
    *(f"accel_{a}" for a in "xyz"),
    *(f"mag_{a}" for a in "xyz"),
    "temp_c",
    "vib_phase_rad",
    "vib_scale",
]
_SEEDS = ("route", "imu", "mag", "drive_imu", "stream_imu", "gps", "gps_outages")


class World:
    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        children = np.random.SeedSequence(scenario.seed).spawn(len(_SEEDS))
        self._seeds = dict(zip(_SEEDS, children, strict=True))
        self.trajectory: Trajectory = generate_trajectory(scenario, self.rng("route"))
        self.imu_model = ImuModel(scenario.imu, self.rng("imu"))
        self.mag_model = MagModel(
            scenario.mag, scenario.place.field_ned_gauss, scenario.duration_s, self.rng("mag")
        )
        self.gps_no_fix = no_fix_windows(scenario.gps, scenario.duration_s, self.rng("gps_outages"))
        tr = self.trajectory
        t = tr.t_s
        self.truth = GridTable(
            GRID_HZ,
            {
                "heading_rad": tr.heading_rad,
                "pitch_rad": tr.pitch_rad,
                "roll_rad": tr.roll_rad,
                "course_rad": tr.course_rad,
                "lat_deg": tr.lat_deg,
                "lon_deg": tr.lon_deg,
                "alt_m": tr.alt_m,
                "speed_mps": tr.speed_mps,
                "distance_m": tr.distance_m,
                "v_north_mps": tr.v_ned_mps[:, 0],
                "v_east_mps": tr.v_ned_mps[:, 1],
            },
        )
        imu = self.imu_model
        gyro = imu.gyro_deterministic_dps(t, np.degrees(tr.rate_body_rps))
        accel = imu.accel_deterministic_g(tr.specific_force_g)
        mag, disturbed = self.mag_model.measured_deterministic(t, tr.dcm, imu.mounting)
        self.mag_disturbed_grid = disturbed
        firing_hz = 2.0 * tr.rpm / 60.0
        phase = np.concatenate([[0.0], np.cumsum(np.pi * (firing_hz[1:] + firing_hz[:-1]))])
        phase /= GRID_HZ
        scale = np.sqrt(tr.rpm / max(scenario.vehicle.idle_rpm, 1.0))
        columns = {}
        for i, a in enumerate("xyz"):
            columns[f"gyro_{a}"] = gyro[:, i]
        for i, a in enumerate("xyz"):
            columns[f"accel_{a}"] = accel[:, i]
        for i, a in enumerate("xyz"):
            columns[f"mag_{a}"] = mag[:, i]
        columns["temp_c"] = imu.temperature_c(t)
        columns["vib_phase_rad"] = phase
        columns["vib_scale"] = scale
        self.sensors = GridTable(GRID_HZ, columns)

    @classmethod
    def from_scenario(
        cls, name_or_path: str | Path | Scenario, seed: int | None = None, clean: bool = False
    ) -> World:
        """A world for a shipped scenario name, a TOML path or a Scenario; `seed` overrides
        the scenario's; `clean` removes every sensor error (Scenario.clean)."""
        sc = (
            name_or_path.with_seed(seed)
            if isinstance(name_or_path, Scenario)
            else load_scenario(name_or_path, seed)
        )
        return cls(sc.clean() if clean else sc)

    def rng(self, name: str) -> np.random.Generator:
        """A fresh generator of one named stream (the same numbers every time)."""
        return np.random.default_rng(self._seeds[name])

    @property
    def duration_s(self) -> float:
        return self.scenario.duration_s

    @property
    def declination_deg(self) -> float:
        return self.mag_model.declination_deg

    @property
    def field_norm_gauss(self) -> float:
        return float(np.linalg.norm(self.mag_model.field_ned_gauss))

    @property
    def dip_deg(self) -> float:
        """Inclination of the Earth's field, positive down."""
        return self.mag_model.dip_deg

    @property
    def field_ned_gauss(self) -> tuple[float, float, float]:
        n, e, d = self.mag_model.field_ned_gauss
        return (float(n), float(e), float(d))

    def imu_source(self) -> StreamingImu:
        """A fresh `ImuSource` over this world (sensor axes, unquantized)."""
        return StreamingImu(self)

    def gps_source(self) -> GpsModel:
        """A fresh `GpsSource` over this world."""
        return GpsModel(
            self.scenario.gps,
            self.truth,
            deg_per_meter(self.scenario.place.lat_deg),
            self.rng("gps"),
            self.gps_no_fix,
        )


class StreamingImu:
    """`ImuSource` of a World: interpolates the precomputed deterministic outputs and steps
    the random processes (white noise, bias random walk) by the time since the last call."""

    _BLOCK = 4096

    def __init__(self, world: World) -> None:
        self._world = world
        self._data = world.sensors.data
        self._rate = world.sensors.rate_hz
        self._last = len(self._data) - 1
        model = world.imu_model
        self._model = model
        self._mag = world.mag_model
        self._rng = world.rng("stream_imu")
        self._buf = self._rng.standard_normal((self._BLOCK, 15))
        self._k = 0
        # gyro and accel random walks side by side: deg/s then g
        self._walk = np.zeros(6)
        self._walk_k = np.repeat(
            [model.random_walk_dps_per_rts, model.accel_random_walk_g_per_rts], 3
        )
        self._walking = bool(self._walk_k.any())
        self._add = np.zeros(9)
        w = model.vibration_weights()
        self._vib = [np.concatenate([w[i], np.zeros(3)]) for i in range(3)]
        self._t_last: float | None = None
        self._bw = world.scenario.imu.gyro.bandwidth_hz
        self._sigma_cache: tuple[float, np.ndarray] = (-1.0, np.zeros(9))

    @property
    def random_walk_dps(self) -> np.ndarray:
        """The gyro bias random walk's current value (sensor axes)."""
        return self._walk[:3].copy()

    def _sigmas(self, dt: float) -> np.ndarray:
        if self._sigma_cache[0] == dt:
            return self._sigma_cache[1]
        g, a = self._model.noise_sigmas(dt)
        bw = min(self._bw, 0.5 / dt) if dt > 0 else self._bw
        m = float(self._mag.noise_sigma_gauss(bw))
        sig = np.array([g, g, g, a, a, a, m, m, m], dtype=float)
        self._sigma_cache = (dt, sig)
        return sig

    def sample(self, t_s: float) -> ImuReading:
        dt = 0.0 if self._t_last is None else t_s - self._t_last
        if dt < 0:
            raise ValueError(f"time went backwards: {t_s} after {self._t_last}")
        self._t_last = t_s
        if self._k >= self._BLOCK:
            self._buf = self._rng.standard_normal((self._BLOCK, 15))
            self._k = 0
        n = self._buf[self._k]
        self._k += 1
        if dt > 0.0 and self._walking:
            self._walk += self._walk_k * (math.sqrt(dt) * n[9:15])
            self._add[:6] = self._walk
        x = t_s * self._rate
        i = int(x)
        if x <= 0.0:
            row = self._data[0]
        elif i >= self._last:
            row = self._data[self._last]
        else:
            lo = self._data[i]
            row = lo + (x - i) * (self._data[i + 1] - lo)
        phase = float(row[10])
        scale = float(row[11])
        out = (
            row[:9]
            + self._sigmas(round(dt, 9)) * n[:9]
            + self._add
            + (scale * math.sin(phase)) * self._vib[0]
            + (scale * math.sin(2.0 * phase + 0.9)) * self._vib[1]
            + (scale * math.sin(phase + 0.7)) * self._vib[2]
        ).tolist()
        return ImuReading(
            gyro_dps=(out[0], out[1], out[2]),
            accel_g=(out[3], out[4], out[5]),
            mag_gauss=None if self._mag.lost_one(t_s) else (out[6], out[7], out[8]),
            temp_c=float(row[9]),
        )
