"""The drives the heading benchmark runs on, each with what scoring it needs.

- Simulated drives (`paper10`, `city30`, `long60`, ...): generated in memory by the simulator
  (the code behind `gyrogate sim drive`), scored against the true heading. The declination,
  field and dip are the scenario's (what the World Magnetic Model would give a deployed box).
- `clean`: a sanity drive with perfect sensors where every method should be near perfect before
  any comparison is trusted: the simulator's `clean10` scenario when it ships, otherwise the
  small exact drive of gyrogate.bench.synthetic.
- `exact`: that small exact drive by name, always (checks conventions where the simulator's
  clean drive also checks the car's own accelerations).
- `town`: the real VN-100 car drive (`default_data_dir()`), magnetometer calibrated with a
  horizontal fit on the circle drive, no declination given (the mounting yaw and the
  declination are unknown), GPS fed under the masked protocol and scored inside the masks.
- any directory holding imu.csv + gps.csv (+ truth.csv, + vn100.csv).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gyrogate.csvio import read_gps_csv, read_imu_csv, read_table
from gyrogate.errors import UsageError
from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

from .heading import mask_windows, masked_gps
from .peer_ins import VN100_SPEC, InsSensorSpec

# Seeds the estimator and the bench were tuned and tested on: each scenario's own seed (paper10
# and clean10 2011, city30 30, long60 60), 7, and 1-6 and 8-13 (long60's tunnel and dark
# windows looked at on more drives than four). Never scored.
TUNING_SEEDS = (2011, 30, 60, 7, *range(1, 7), *range(8, 14))
# The scored seeds: never used for tuning.
SCORED_SEEDS = (101, 102, 103, 104, 105)
PROTOCOLS = ("fed", "masked")

ADIS16405_GYRO_RANGE_DPS = 300.0
VN100_GYRO_RANGE_DPS = 2000.0
CLEAN_SCENARIO = "clean10"


@dataclass
class Drive:
    """name; imu; gps_fed: what the methods get; gps_ref: the reference course (real drives);
    declination_deg: told to our methods (None: unknown); peer_declination_deg: told to peers
    (they cannot learn it, and course scoring removes a constant offset anyway);
    truth_*: the true heading per time (simulated drives); windows: masked-protocol windows;
    recorded_peers: estimates recorded by other systems (the VN-100's own yaw)."""

    name: str
    imu: ImuSeries
    gps_fed: GpsSeries
    gps_ref: GpsSeries
    declination_deg: float | None
    peer_declination_deg: float
    gyro_range_dps: float
    truth_t_s: np.ndarray | None = None
    truth_heading_deg: np.ndarray | None = None
    truth_bias_dps: np.ndarray | None = None
    mag_field_gauss: float | None = None
    mag_dip_deg: float | None = None
    windows: list[tuple[float, float]] | None = None
    recorded_peers: dict[str, HeadingSeries] = field(default_factory=dict)
    note: str = ""
    seed: int | None = None
    ins_spec: InsSensorSpec = field(default_factory=InsSensorSpec)
    protocol: str = "fed"

    @property
    def scoring(self) -> str:
        if self.truth_heading_deg is not None:
            return "truth"
        return "course-masked" if self.windows is not None else "course"


def under_protocol(
    drive: Drive, protocol: str, period_s: float = 120.0, masked_s: float = 60.0
) -> Drive:
    """The drive as fed under a protocol: `fed`, the GPS as recorded; `masked`, no fix for
    masked_s of every period_s, scored inside those windows."""
    if protocol == drive.protocol:
        return drive
    if protocol == "fed":
        return dataclasses.replace(drive, gps_fed=drive.gps_ref, windows=None, protocol="fed")
    if protocol != "masked":
        raise UsageError(f"unknown protocol {protocol!r} (known: {', '.join(PROTOCOLS)})")
    windows = mask_windows(drive.gps_ref, period_s, masked_s)
    return dataclasses.replace(
        drive, gps_fed=masked_gps(drive.gps_ref, windows), windows=windows, protocol="masked"
    )


def default_data_dir() -> Path:
    """Where the VN-100 town and circle recordings are (`town_imu.csv`, `town_gps.csv`,
    `circle_imu.csv`, `circle_gps.csv`, as the public EECE5554 lab 5 data set has them):
    $GYROGATE_VN100_DIR, else `data/vn100-car` in the checkout. The tests and the bench skip
    the drive when it is not there."""
    env = os.environ.get("GYROGATE_VN100_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1] / "data" / "vn100-car"


def _read_truth(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    cols = read_table(path, ("t", "heading_deg"))
    bias = None
    if all(f"bias_{a}_dps" in cols for a in "xyz"):
        bias = np.column_stack([cols[f"bias_{a}_dps"] for a in "xyz"])
    return cols["t"], cols["heading_deg"], bias


def _recorded_peer(path: Path) -> HeadingSeries:
    cols = read_table(path, ("t", "heading_deg"))
    n = len(cols["t"])
    nan = np.full(n, np.nan)
    return HeadingSeries(
        cols["t"],
        cols["heading_deg"],
        cols.get("pitch_deg", nan),
        cols.get("roll_deg", nan),
        np.full((n, 3), np.nan),
        nan,
    )


def load_dir(
    path: str | Path,
    name: str | None = None,
    declination_deg: float | None = 0.0,
    gyro_range_dps: float = ADIS16405_GYRO_RANGE_DPS,
) -> Drive:
    """A replay directory: imu.csv, gps.csv, optional truth.csv and vn100.csv."""
    d = Path(path)
    if not (d / "imu.csv").exists():
        raise UsageError(f"{d}: no imu.csv")
    imu = read_imu_csv(d / "imu.csv")
    gps = read_gps_csv(d / "gps.csv") if (d / "gps.csv").exists() else GpsSeries.empty()
    drive = Drive(
        name or d.name,
        imu,
        gps,
        gps,
        declination_deg,
        declination_deg or 0.0,
        gyro_range_dps,
    )
    if (d / "truth.csv").exists():
        drive.truth_t_s, drive.truth_heading_deg, drive.truth_bias_dps = _read_truth(
            d / "truth.csv"
        )
    if (d / "vn100.csv").exists():
        drive.recorded_peers["vn100"] = _recorded_peer(d / "vn100.csv")
    return drive


def _sim_scenarios() -> list[str]:
    try:
        from gyrogate.sim.scenario import scenario_names
    except ImportError:
        return []
    return scenario_names()


def sim_drive(
    name: str, seed: int | None, workdir: Path | None = None, calibrate_mag: bool = True
) -> Drive:
    """Simulate a drive in memory (gyrogate.sim: World + generate_drive, the same code as
    `gyrogate sim drive`); with workdir, also write its replay CSVs there for later use.

    calibrate_mag: remove the car's hard and soft iron (the simulator's own values) from the
    magnetometer before any method sees it, for ours and the peers alike. A deployed box runs
    with a `gyrogate calibrate mag` file, and every peer's authors require a calibrated
    magnetometer; uncalibrated iron costs the peers 10-30 degrees on its own.
    """
    from gyrogate.sim.drive import generate_drive, write_drive
    from gyrogate.sim.world import World

    world = World.from_scenario(name, seed=seed)
    sim = generate_drive(world)
    scenario = world.scenario
    mag_note = "mag raw"
    if calibrate_mag:
        mounting = world.imu_model.mounting
        # sensor = car @ M^T @ S^T + h, and the series is sensor @ M (car axes).
        hard_car = world.mag_model.hard_iron_gauss @ mounting
        soft_car_t = mounting.T @ world.mag_model.soft_iron.T @ mounting
        mag = (sim.imu.mag_gauss - hard_car) @ np.linalg.inv(soft_car_t)
        sim.imu = ImuSeries(sim.imu.t_s, sim.imu.gyro_dps, sim.imu.accel_g, mag)
        mag_note = "mag calibrated with the true iron"
    if workdir is not None:
        write_drive(sim, workdir / (name if seed is None else f"{name}-seed{seed}"))
    n, e, d = scenario.place.field_ned_gauss
    truth = sim.truth
    bias = np.column_stack([truth[f"bias_{a}_dps"] for a in "xyz"])
    return Drive(
        name,
        sim.imu,
        sim.gps,
        sim.gps,
        scenario.declination_deg,
        scenario.declination_deg,
        float(scenario.imu.gyro.range_dps),
        truth_t_s=truth["t"],
        truth_heading_deg=truth["heading_deg"],
        truth_bias_dps=bias,
        # What the World Magnetic Model would tell a deployed box about this place.
        mag_field_gauss=float(np.linalg.norm([n, e, d])),
        mag_dip_deg=float(np.degrees(np.arctan2(d, np.hypot(n, e)))),
        note=f"simulated, seed {scenario.seed}, {sim.rate_hz:g} Hz, {mag_note}",
        seed=scenario.seed,
        ins_spec=_sim_ins_spec(scenario),
    )


def _sim_ins_spec(scenario) -> InsSensorSpec:
    """The simulated IMU's own specification (what its datasheet says about it)."""
    gyro, accel, temp = scenario.imu.gyro, scenario.imu.accel, scenario.imu.temperature
    warmup_c = abs(temp.end_c - temp.start_c)
    return InsSensorSpec(
        gyro_temp_walk_dps_rts=gyro.temp_coeff_dps_per_c * warmup_c / np.sqrt(temp.tau_s),
        gyro_noise_dps_rthz=max(gyro.noise_density_dps_rthz, 1e-4),
        gyro_bias_dps=max(gyro.bias_dps, 0.01),
        gyro_bias_instability_dps=max(gyro.bias_instability_dps, 1e-4),
        accel_noise_mg_rthz=max(accel.noise_density_mg_rthz, 0.01),
        accel_bias_mg=max(accel.bias_mg, 0.1),
        accel_bias_instability_mg=max(accel.bias_instability_mg, 0.01),
    )


def synthetic_clean_drive() -> Drive:
    """The exact sanity drive of gyrogate.bench.synthetic."""
    from .synthetic import clean_drive as synthetic_clean

    # Gentle turns at walking pace: the centripetal acceleration (0.02 g) tilts no filter by
    # more than a degree, so what remains is conventions, units and declination.
    c = synthetic_clean(
        duration_s=180.0,
        rate_hz=100.0,
        speed_mps=2.0,
        turns=((30.0, 5.0, 36.0), (90.0, -5.0, 54.0), (150.0, 5.0, 18.0)),
    )
    return Drive(
        "exact",
        c.imu,
        c.gps,
        c.gps,
        c.declination_deg,
        c.declination_deg,
        ADIS16405_GYRO_RANGE_DPS,
        truth_t_s=c.imu.t_s,
        truth_heading_deg=c.truth_heading_deg,
        truth_bias_dps=np.zeros((len(c.imu), 3)),
        note="exact synthetic drive: no bias, no noise, 2 m/s, 5 deg/s turns",
    )


def fit_horizontal_mag(mag_gauss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hard iron (3,) and soft iron (3, 3) from a drive in circles on level ground (the
    horizontal fit of `gyrogate calibrate mag`)."""
    from gyrogate.estimator.magcal import CalibrationRefused, fit_horizontal

    try:
        cal = fit_horizontal(mag_gauss)
    except CalibrationRefused as exc:
        raise UsageError(f"magnetometer circle fit: {exc}") from None
    return np.asarray(cal.hard_iron_gauss), np.asarray(cal.soft_iron)


def town_drive(data_dir: Path | None = None, period_s: float = 120.0, masked_s: float = 60.0):
    """The real town drive under the masked-GPS protocol."""
    from gyrogate.importers import read_vn100_gps, read_vn100_imu

    d = data_dir or default_data_dir()
    if not (d / "town_imu.csv").exists():
        raise UsageError(f"{d}: no town_imu.csv (set GYROGATE_VN100_DIR)")
    imu, peer, _ = read_vn100_imu(d / "town_imu.csv")
    gps, _ = read_vn100_gps(d / "town_gps.csv")
    note = "mag uncalibrated"
    if (d / "circle_imu.csv").exists():
        circle, _, _ = read_vn100_imu(d / "circle_imu.csv")
        hard, soft = fit_horizontal_mag(circle.mag_gauss)
        imu = ImuSeries(imu.t_s, imu.gyro_dps, imu.accel_g, (imu.mag_gauss - hard) @ soft.T)
        note = "mag calibrated on circle drive (horizontal fit)"
    windows = mask_windows(gps, period_s, masked_s)
    n = len(peer.t_s)
    vn = HeadingSeries(
        peer.t_s,
        peer.heading_deg,
        peer.pitch_deg,
        peer.roll_deg,
        np.full((n, 3), np.nan),
        np.full(n, np.nan),
    )
    return Drive(
        "town",
        imu,
        masked_gps(gps, windows),
        gps,
        None,
        0.0,
        VN100_GYRO_RANGE_DPS,
        windows=windows,
        recorded_peers={"vn100": vn},
        ins_spec=VN100_SPEC,
        protocol="masked",
        note=f"real VN-100 drive, GPS masked {masked_s:.0f} s of every {period_s:.0f} s, "
        f"{note}, declination not given",
    )


def get_drive(
    name: str, seed: int | None, workdir: Path | None = None, calibrate_mag: bool = True
) -> Drive:
    """A drive by name (`town`, `clean`, a simulator scenario) or by directory path."""
    if name == "town":
        return town_drive()
    if name == "exact":
        return synthetic_clean_drive()
    if name == "clean":
        # The simulator's sanity scenario (paper10's course with perfect sensors) if shipped.
        if CLEAN_SCENARIO in _sim_scenarios():
            drive = sim_drive(CLEAN_SCENARIO, seed, workdir, calibrate_mag)
            drive.name = "clean"
            drive.note = f"{CLEAN_SCENARIO}: {drive.note}, perfect sensors"
            return drive
        drive = synthetic_clean_drive()
        drive.name = "clean"
        return drive
    path = Path(name)
    if path.is_dir():
        return load_dir(path)
    return sim_drive(name, seed, workdir, calibrate_mag)
