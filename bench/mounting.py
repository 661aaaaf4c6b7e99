"""Benchmark of the online mounting alignment (`gyrogate bench mounting`).

Each scored seed drives city30's town (its receiver's multipath, stalled fixes and no-fix
spells included) with the IMU in a random 3-D mounting drawn from the seed (a uniformly
random rotation: any roll, pitch and yaw, upside down and on its side included), the
declination known (as the World Magnetic Model gives it on a car). Scored:
- the learned mounting's error about each of the car's axes after `learn_s` (3 minutes);
- the heading's RMS from `learn_s` to the end, learned against given (the same drive with the
  mounting told to the estimator), and their ratio;
- before the mounting is learned, how often the heading's error is within 2 sigma;
- the knocked-loose case: the same drive with the box knocked into another random mounting
  at `knock_s`; the change found, and the mounting's error `learn_s` after the knock.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from gyrogate.estimator.api import EstimatorContext
from gyrogate.estimator.fused import FusedEstimator
from gyrogate.estimator.mounting import rotation_error_deg, rotation_from_rpy, rpy_from_rotation
from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

from .peers import quat_to_matrix

# Seeds the mounting alignment was tuned on (never scored): city30's own and 7.
TUNING_SEEDS = (30, 7)
SCORED_SEEDS = (101, 102, 103, 104, 105)
SCENARIO = "city30"


def random_rpy_deg(rng: np.random.Generator) -> tuple[float, float, float]:
    """A uniformly random rotation as ZYX roll, pitch, yaw (deg)."""
    q = rng.standard_normal(4)
    r = quat_to_matrix(q[None, :])[0]
    return rpy_from_rotation(r)


def mountings_for(seed: int) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The seed's mounting and the one the box is knocked into."""
    rng = np.random.default_rng([seed, 16405])
    return random_rpy_deg(rng), random_rpy_deg(rng)


def run_blocks(
    est: FusedEstimator,
    imu: ImuSeries,
    gps: GpsSeries,
    at_s: tuple[float, ...] = (),
    resume: bool = False,
) -> tuple[HeadingSeries, dict[float, dict[str, Any]]]:
    """The drive in 40-frame blocks as the daemon feeds it; mounting_status() at the first
    block ending at or after each time in at_s (seconds from the start). resume: the
    estimator has seen the drive up to imu's first sample (no fix before it is fed again)."""
    parts = []
    status: dict[float, dict[str, Any]] = {}
    waiting = sorted(at_s)
    n = len(imu)
    t0 = float(imu.t_s[0])
    for start in range(0, n, 40):
        block = imu.slice(start, start + 40)
        stop = imu.t_s[start + 40] if start + 40 < n else math.inf
        first = -math.inf if start == 0 and not resume else block.t_s[0]
        parts.append(est.update(block, gps.between(first, stop)))
        while waiting and float(block.t_s[-1]) - t0 >= waiting[0]:
            status[waiting.pop(0)] = est.mounting_status()
    return HeadingSeries.concatenate(parts), status


def _axis_errors(status: dict[str, Any], rpy_true: tuple[float, float, float]) -> list[float]:
    r = rotation_from_rpy(status["roll_deg"], status["pitch_deg"], status["yaw_deg"])
    return [round(float(v), 3) for v in rotation_error_deg(r, rotation_from_rpy(*rpy_true))]


def run_seed(
    seed: int,
    duration_s: float = 600.0,
    learn_s: float = 180.0,
    knock_s: float = 300.0,
    rate_hz: float = 100.0,
) -> dict[str, Any]:
    from gyrogate.sim.drive import generate_drive
    from gyrogate.sim.scenario import load_scenario
    from gyrogate.sim.world import World

    rpy, knocked = mountings_for(seed)
    base = load_scenario(SCENARIO, seed=seed)
    base = dataclasses.replace(base, duration_s=duration_s)

    def drive_with(**imu: Any) -> tuple[Any, World]:
        sc = dataclasses.replace(base, imu=dataclasses.replace(base.imu, **imu))
        world = World(sc)
        return generate_drive(world, rate_hz), world

    drive, world = drive_with(mount_rpy_deg=list(rpy))
    ctx = EstimatorContext(world.declination_deg, world.field_norm_gauss, world.dip_deg)
    t = drive.imu.t_s - drive.imu.t_s[0]
    truth = drive.truth["heading_deg"]

    def errors(out: HeadingSeries) -> np.ndarray:
        return np.asarray((out.heading_deg - truth + 180.0) % 360.0 - 180.0)

    learned_out, status = run_blocks(FusedEstimator(ctx), drive.imu, drive.gps, (learn_s,))
    given_ctx = dataclasses.replace(ctx, mounting_rpy_deg=rpy)
    given_out, _ = run_blocks(FusedEstimator(given_ctx), drive.imu, drive.gps)
    e_learned, e_given = errors(learned_out), errors(given_out)
    after = t >= learn_s
    early = (t >= 10.0) & (t < learn_s)
    rms_learned = float(np.sqrt(np.mean(e_learned[after] ** 2)))
    rms_given = float(np.sqrt(np.mean(e_given[after] ** 2)))
    within = np.abs(e_learned[early]) <= 2.0 * learned_out.heading_sigma_deg[early]

    kdrive, _ = drive_with(
        mount_rpy_deg=list(rpy), remount_t_s=knock_s, remount_rpy_deg=list(knocked)
    )
    kest = FusedEstimator(ctx)
    kout, kstatus = run_blocks(kest, kdrive.imu, kdrive.gps, (knock_s + learn_s,))
    e_knock = np.asarray((kout.heading_deg - kdrive.truth["heading_deg"] + 180.0) % 360.0 - 180.0)
    k_after = t >= knock_s
    k_within = np.abs(e_knock[k_after]) <= 2.0 * kout.heading_sigma_deg[k_after]
    return {
        "seed": seed,
        "mount_rpy_deg": [round(v, 2) for v in rpy],
        "learned_at_s": learn_s,
        "axis_error_deg": _axis_errors(status[learn_s], rpy),
        "sigma_deg": round(status[learn_s]["sigma_deg"], 3),
        "learned": status[learn_s]["learned"],
        "heading_rms_learned_deg": round(rms_learned, 4),
        "heading_rms_given_deg": round(rms_given, 4),
        "heading_rms_ratio": round(rms_learned / rms_given, 4),
        "heading_max_learned_deg": round(float(np.abs(e_learned[after]).max()), 3),
        "before_learned_within_2sigma": round(float(within.mean()), 4),
        "knock": {
            "at_s": knock_s,
            "to_rpy_deg": [round(v, 2) for v in knocked],
            "changes_found": kstatus[knock_s + learn_s]["changes"],
            "axis_error_deg": _axis_errors(kstatus[knock_s + learn_s], knocked),
            "after_within_2sigma": round(float(k_within.mean()), 4),
            "heading_max_after_deg": round(float(np.abs(e_knock[k_after]).max()), 3),
        },
    }


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    worst_axis = max(max(abs(v) for v in r["axis_error_deg"]) for r in rows)
    worst_knock = max(max(abs(v) for v in r["knock"]["axis_error_deg"]) for r in rows)
    return {
        "worst_axis_error_deg": worst_axis,
        "worst_heading_rms_ratio": max(r["heading_rms_ratio"] for r in rows),
        "mean_heading_rms_ratio": round(float(np.mean([r["heading_rms_ratio"] for r in rows])), 4),
        "worst_before_learned_within_2sigma": min(r["before_learned_within_2sigma"] for r in rows),
        "knocks_found": sum(1 for r in rows if r["knock"]["changes_found"] >= 1),
        "worst_knock_axis_error_deg": worst_knock,
        "targets": {
            "axis_error_within_1deg": worst_axis <= 1.0,
            "heading_rms_within_10pct_of_given": max(r["heading_rms_ratio"] for r in rows) <= 1.1,
        },
    }


def markdown_table(report: dict[str, Any]) -> str:
    lines = [
        "| seed | mounting roll, pitch, yaw (deg) | error x, y, z at 3 min (deg) | sigma | "
        "heading RMS learned / given (deg) | within 2 sigma before learned | knock: found, "
        "error 3 min after (deg) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in report["seeds"]:
        k = r["knock"]
        lines.append(
            f"| {r['seed']} | {', '.join(f'{v:.0f}' for v in r['mount_rpy_deg'])} | "
            f"{', '.join(f'{v:+.2f}' for v in r['axis_error_deg'])} | {r['sigma_deg']:.2f} | "
            f"{r['heading_rms_learned_deg']:.3f} / {r['heading_rms_given_deg']:.3f} | "
            f"{100 * r['before_learned_within_2sigma']:.1f} % | "
            f"{'yes' if k['changes_found'] else 'no'}, "
            f"{', '.join(f'{v:+.2f}' for v in k['axis_error_deg'])} |"
        )
    return "\n".join(lines) + "\n"
