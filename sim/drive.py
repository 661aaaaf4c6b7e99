"""A whole simulated drive at once: sensor series, GPS fixes and the truth, CSV and summary.

`generate_drive(world, rate_hz)` samples the world's models vectorized at the reader's rate
(what the gateway would have recorded: quantized to the LSB, saturated at 14 bits, in the
car's FRD axes, or in the sensor's when the scenario sets `imu.mount_rpy_deg`);
`write_drive` writes imu.csv, gps.csv and truth.csv in the replay format; `summarize` says
how far plain gyro integration drifts (the paper's Figures 5-6).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gyrogate import csvio
from gyrogate.drivers.adis16405 import registers as reg
from gyrogate.records import GpsSeries, ImuSeries
from gyrogate.sim.imu_model import noise_bandwidth_hz, quantize
from gyrogate.sim.mag_model import in_windows
from gyrogate.sim.motion import TruthEvent, pulse_specific_force_g
from gyrogate.sim.world import World

STATIC_BASELINE_S = 5.0  # the paper's static compensation: the first 1200 samples at 240 Hz

TRUTH_FORMATS = {
    "t": ".6f",
    "heading_deg": ".4f",
    "pitch_deg": ".4f",
    "roll_deg": ".4f",
    "lat": ".8f",
    "lon": ".8f",
    "speed_mps": ".3f",
    "bias_x_dps": ".5f",
    "bias_y_dps": ".5f",
    "bias_z_dps": ".5f",
    "course_deg": ".4f",
    "temp_c": ".3f",
    "mag_disturbed": ".0f",
    "mag_lost": ".0f",
    "gps_outage": ".0f",
}


@dataclass
class Drive:
    """A simulated recording: `imu` (as decoded, quantized), `gps`, and `truth` columns at the
    IMU times (degrees, deg/s, m/s; heading in [0, 360); flags 0/1)."""

    world: World
    rate_hz: float
    imu: ImuSeries
    gps: GpsSeries
    truth: dict[str, np.ndarray]
    events: list[TruthEvent] = field(default_factory=list)


def generate_drive(world: World, rate_hz: float = 240.0) -> Drive:
    imu_s = world.scenario.imu
    if imu_s.remount_t_s > 0.0:
        return _remounted(world, rate_hz)
    if not 1.0 <= rate_hz <= reg.MAX_SAMPLE_RATE_HZ:
        raise ValueError(f"rate_hz={rate_hz} outside 1..{reg.MAX_SAMPLE_RATE_HZ}")
    dt = 1.0 / rate_hz
    n = math.floor(world.duration_s * rate_hz + 1e-9) + 1
    t = np.arange(n) * dt
    imu, mag_model = world.imu_model, world.mag_model
    det = world.sensors.at(t)
    rng = world.rng("drive_imu")

    sig_g, sig_a = imu.noise_sigmas(dt)
    sig_m = mag_model.noise_sigma_gauss(
        noise_bandwidth_hz(dt, world.scenario.imu.gyro.bandwidth_hz)
    )
    vib_g, vib_a = imu.vibration(det[:, 10], det[:, 11])
    walk = imu.random_walk(n, dt, rng)
    gyro = det[:, 0:3] + walk + vib_g + sig_g * rng.standard_normal((n, 3))
    accel = det[:, 3:6] + vib_a + sig_a * rng.standard_normal((n, 3))
    if world.scenario.events:
        # the pulses are tens of ms: made at the sample rate, not on the motion grid
        accel += pulse_specific_force_g(world.scenario, t) @ imu.mounting.T
    accel += imu.random_walk(n, dt, rng, imu.accel_random_walk_g_per_rts)
    mag = det[:, 6:9] + sig_m * rng.standard_normal((n, 3))
    lost = mag_model.lost(t)
    mag[lost] = np.nan

    gyro = quantize(gyro, imu.gyro_lsb_dps)
    accel = quantize(accel, imu.accel_lsb_g)
    mag = quantize(mag, reg.MAG_GAUSS_PER_LSB)
    # What the gateway records: the sensor's axes with the configured mounting undone (v = C^T
    # v_sensor, i.e. rows @ C); any further rotation (`imu.mount_rpy_deg`) stays in them.
    decoded = imu.configured
    series = ImuSeries(
        t_s=t, gyro_dps=gyro @ decoded, accel_g=accel @ decoded, mag_gauss=mag @ decoded
    )
    car = imu.mounting  # the truth in the car's axes

    gps_model = world.gps_source()
    gps = gps_model.series(gps_model.fix_times(world.duration_s))

    truth_cols = world.truth.at(
        t, ["heading_rad", "pitch_rad", "roll_rad", "lat_deg", "lon_deg", "speed_mps", "course_rad"]
    )
    bias_car = (imu.gyro_bias_dps(t) + walk) @ car
    disturbed = np.interp(t, world.trajectory.t_s, world.mag_disturbed_grid.astype(float)) > 0.5
    truth = {
        "t": t,
        "heading_deg": np.degrees(truth_cols[:, 0]) % 360.0,
        "pitch_deg": np.degrees(truth_cols[:, 1]),
        "roll_deg": np.degrees(truth_cols[:, 2]),
        "lat": truth_cols[:, 3],
        "lon": truth_cols[:, 4],
        "speed_mps": truth_cols[:, 5],
        "bias_x_dps": bias_car[:, 0],
        "bias_y_dps": bias_car[:, 1],
        "bias_z_dps": bias_car[:, 2],
        "course_deg": np.degrees(truth_cols[:, 6]) % 360.0,
        "temp_c": det[:, 9],
        "mag_disturbed": disturbed.astype(float),
        "mag_lost": lost.astype(float),
        "gps_outage": in_windows(t, world.gps_no_fix).astype(float),
    }
    return Drive(
        world=world,
        rate_hz=rate_hz,
        imu=series,
        gps=gps,
        truth=truth,
        events=list(world.trajectory.events),
    )


def _remounted(world: World, rate_hz: float) -> Drive:
    """The drive with the sensor knocked into another mounting at imu.remount_t_s: the same
    world (route, sensor constants, noise) seen through each mounting, joined at that time."""
    sc = world.scenario
    before = dataclasses.replace(sc.imu, remount_t_s=0.0)
    after = dataclasses.replace(before, mount_rpy_deg=list(sc.imu.remount_rpy_deg))
    first = generate_drive(World(dataclasses.replace(sc, imu=before)), rate_hz)
    second = generate_drive(World(dataclasses.replace(sc, imu=after)), rate_hz)
    late = first.imu.t_s >= sc.imu.remount_t_s
    for name in ("gyro_dps", "accel_g", "mag_gauss"):
        getattr(first.imu, name)[late] = getattr(second.imu, name)[late]
    for name in ("bias_x_dps", "bias_y_dps", "bias_z_dps"):
        first.truth[name][late] = second.truth[name][late]
    first.world = world
    return first


def write_drive(drive: Drive, out_dir: str | Path) -> dict[str, Path]:
    """imu.csv, gps.csv and truth.csv into `out_dir` (created if missing), and
    truth_events.csv (kind,label,start_s,end_s,peak_g) when the scenario put events in."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / f"{name}.csv" for name in ("imu", "gps", "truth")}
    csvio.write_imu_csv(paths["imu"], drive.imu)
    csvio.write_gps_csv(paths["gps"], drive.gps)
    csvio.write_columns(paths["truth"], drive.truth, TRUTH_FORMATS)
    if drive.events:
        paths["truth_events"] = out / "truth_events.csv"
        lines = ["kind,label,start_s,end_s,peak_g"]
        lines += [
            f"{e.kind},{e.label},{e.start_s:.3f},{e.end_s:.3f},{e.peak_g:.3f}" for e in drive.events
        ]
        paths["truth_events"].write_text("\n".join(lines) + "\n", encoding="utf-8")
    return paths


def integrate_heading_deg(
    t_s: np.ndarray,
    gz_dps: np.ndarray,
    start_deg: float,
    bias_dps: float = 0.0,
    wrap: bool = True,
) -> np.ndarray:
    """Trapezoidal integration of the Z gyro (the paper's eq. (1)), heading in [0, 360)
    (or unwrapped with wrap=False)."""
    rate = gz_dps - bias_dps
    steps = 0.5 * (rate[1:] + rate[:-1]) * np.diff(t_s)
    heading = start_deg + np.concatenate([[0.0], np.cumsum(steps)])
    return heading % 360.0 if wrap else heading


@dataclass(frozen=True)
class DriveSummary:
    scenario: str
    seed: int
    duration_s: float
    samples: int
    rate_hz: float
    distance_m: float
    turns: int
    gps_fixes: int
    gps_valid: int
    mag_lost_s: float
    mag_disturbed_s: float
    raw_drift_end_deg: float
    raw_drift_max_deg: float
    static_drift_end_deg: float
    static_drift_max_deg: float
    static_bias_dps: float


def heading_drift_deg(
    t_s: np.ndarray, gz_dps: np.ndarray, truth_deg: np.ndarray, bias_dps: float = 0.0
) -> np.ndarray:
    """|Z gyro integration - true heading| (deg), accumulated without wrapping at 180."""
    est = integrate_heading_deg(t_s, gz_dps, float(truth_deg[0]), bias_dps, wrap=False)
    truth = np.degrees(np.unwrap(np.radians(truth_deg)))
    return np.abs(est - truth)


def summarize(drive: Drive) -> DriveSummary:
    t = drive.imu.t_s
    gz = drive.imu.gyro_dps[:, 2]
    truth = drive.truth["heading_deg"]
    n_static = max(1, round(STATIC_BASELINE_S * drive.rate_hz))
    static_bias = float(np.mean(gz[:n_static]))
    raw_err = heading_drift_deg(t, gz, truth)
    static_err = heading_drift_deg(t, gz, truth, static_bias)
    dt = 1.0 / drive.rate_hz
    tr = drive.world.trajectory
    return DriveSummary(
        scenario=drive.world.scenario.name,
        seed=drive.world.scenario.seed,
        duration_s=float(t[-1]),
        samples=len(t),
        rate_hz=drive.rate_hz,
        distance_m=float(tr.distance_m[-1]),
        turns=tr.turns,
        gps_fixes=len(drive.gps),
        gps_valid=int(drive.gps.valid.sum()),
        mag_lost_s=float(drive.truth["mag_lost"].sum() * dt),
        mag_disturbed_s=float(drive.truth["mag_disturbed"].sum() * dt),
        raw_drift_end_deg=float(raw_err[-1]),
        raw_drift_max_deg=float(raw_err.max()),
        static_drift_end_deg=float(static_err[-1]),
        static_drift_max_deg=float(static_err.max()),
        static_bias_dps=static_bias,
    )


def format_summary(s: DriveSummary) -> str:
    return "\n".join(
        [
            f"scenario {s.scenario} (seed {s.seed}): {s.duration_s / 60:.1f} min, "
            f"{s.samples} IMU samples at {s.rate_hz:g} Hz, {s.distance_m / 1000:.2f} km, "
            f"{s.turns} turns/roundabouts",
            f"GPS: {s.gps_valid}/{s.gps_fixes} fixes valid; magnetometer lost {s.mag_lost_s:.0f} s,"
            f" disturbed {s.mag_disturbed_s:.0f} s",
            f"Z gyro integration vs true heading (end / max): raw {s.raw_drift_end_deg:.1f} / "
            f"{s.raw_drift_max_deg:.1f} deg; static compensation (first "
            f"{STATIC_BASELINE_S:g} s, bias {s.static_bias_dps:+.3f} deg/s) "
            f"{s.static_drift_end_deg:.1f} / {s.static_drift_max_deg:.1f} deg",
        ]
    )
