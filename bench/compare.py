"""Run our methods and the peers side by side on one drive and score them the same way.

Our methods run only through gyrogate.estimator.api.run_method (40-frame blocks, as in the
daemon), so whatever methods the registry holds are benchmarked; a method whose module is not
there yet is reported as skipped, not as a failure of the benchmark. Peers run through
gyrogate.bench.peers; a peer whose package is not installed is skipped likewise.
Cost is wall time per IMU sample of the estimation alone (no scoring, no file I/O).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from gyrogate.estimator.api import METHODS, EstimatorContext, run_method
from gyrogate.records import HeadingSeries

from .drives import Drive
from .heading import (
    HeadingScore,
    in_windows,
    score_against_course,
    score_against_truth,
    scoring_start,
)
from .peers import PEERS, PeerOptions, peer_available, run_peer

# Our methods that are fed the GPS (the peers say so in PEERS).
OURS_GPS_AIDED = frozenset({"fused"})


def gps_aided(name: str) -> bool:
    """Whether a method or peer uses the GPS it is fed."""
    if name in PEERS:
        return PEERS[name].gps_aided
    return name in OURS_GPS_AIDED


@dataclass
class MethodResult:
    """kind: "ours", "peer" or "recorded" (an estimate recorded by another system)."""

    name: str
    kind: str
    heading: HeadingSeries | None = None
    score: HeadingScore | None = None
    skipped: str | None = None


def score_series(drive: Drive, series: HeadingSeries) -> HeadingScore:
    """Every method of a drive over the same window (gyrogate.bench.heading.scoring_start),
    inside the masked windows when the drive has them."""
    t_from = scoring_start(float(drive.imu.t_s[0]), drive.gps_ref)
    if drive.truth_heading_deg is not None and drive.truth_t_s is not None:
        within = in_windows(series.t_s, drive.windows) if drive.windows is not None else None
        return score_against_truth(
            series.t_s,
            series.heading_deg,
            drive.truth_t_s,
            drive.truth_heading_deg,
            sigma_deg=series.heading_sigma_deg,
            t_from_s=t_from,
            within=within,
        )
    within = in_windows(drive.gps_ref.t_s, drive.windows) if drive.windows is not None else None
    return score_against_course(
        series.t_s, series.heading_deg, drive.gps_ref, within=within, t_from_s=t_from
    )


def _run_ours(drive: Drive, method: str) -> MethodResult:
    context = EstimatorContext(
        declination_deg=drive.declination_deg,
        mag_field_gauss=drive.mag_field_gauss,
        mag_dip_deg=drive.mag_dip_deg,
    )
    t0 = time.perf_counter()
    try:
        series = run_method(method, drive.imu, drive.gps_fed, context)
    except (ImportError, AttributeError) as exc:
        module = METHODS.get(method, "?").split(":")[0]
        return MethodResult(method, "ours", skipped=f"{module} not available ({exc})")
    except Exception as exc:
        return MethodResult(method, "ours", skipped=f"failed: {type(exc).__name__}: {exc}")
    elapsed = time.perf_counter() - t0
    score = score_series(drive, series)
    score.us_per_sample = 1e6 * elapsed / max(1, len(drive.imu))
    return MethodResult(method, "ours", series, score)


def _run_peer(drive: Drive, name: str) -> MethodResult:
    if not peer_available(name):
        return MethodResult(
            name, "peer", skipped=f"package {PEERS[name].package} not installed (bench extra)"
        )
    opts = PeerOptions(
        drive.peer_declination_deg, drive.gyro_range_dps, drive.gps_fed, drive.ins_spec
    )
    t0 = time.perf_counter()
    series = run_peer(name, drive.imu, opts)
    elapsed = time.perf_counter() - t0
    score = score_series(drive, series)
    score.us_per_sample = 1e6 * elapsed / max(1, len(drive.imu))
    return MethodResult(name, "peer", series, score)


def run_drive(
    drive: Drive, methods: list[str], peers: list[str], progress=None
) -> list[MethodResult]:
    """Every requested method, then every peer, then the recorded estimates, on one drive.
    progress: optional callable(label) told before each run starts."""
    results = []
    for method in methods:
        if progress:
            progress(f"{drive.name}: {method}")
        results.append(_run_ours(drive, method))
    for name in peers:
        if progress:
            progress(f"{drive.name}: {name}")
        results.append(_run_peer(drive, name))
    for name, series in drive.recorded_peers.items():
        results.append(MethodResult(name, "recorded", series, score_series(drive, series)))
    return results


def _fmt(x: float | None, width: int = 7, nd: int = 2) -> str:
    return f"{'-':>{width}}" if x is None else f"{x:>{width}.{nd}f}"


def _pct(x: float | None) -> str:
    return _fmt(None if x is None else 100.0 * x, nd=1)


def format_table(drive: Drive, results: list[MethodResult]) -> str:
    """A plain text table of one drive's results."""
    course = drive.scoring != "truth"
    head = f"{'method':<10} {'kind':<8} {'gps':<3} {'rms':>7} {'max':>7}"
    head += (
        f" {'offset':>7} {'rms_abs':>7}"
        if course
        else "".join(f" {f'@{m}min':>7}" for m in (5, 10, 30, 60))
    )
    head += f" {'<=2sig':>7} {'<=3sig':>7} {'t_1deg':>7} {'us/smp':>7} {'n':>7}"
    lines = [f"== {drive.name} ({drive.scoring}, {drive.protocol}) {drive.note}".rstrip(), head]
    for r in results:
        if r.skipped or r.score is None:
            lines.append(f"{r.name:<10} {r.kind:<8} skipped: {r.skipped}")
            continue
        s = r.score
        gps = "yes" if gps_aided(r.name) else "no"
        row = f"{r.name:<10} {r.kind:<8} {gps:<3} {_fmt(s.rms_deg)} {_fmt(s.max_deg)}"
        if course:
            row += f" {_fmt(s.offset_deg)} {_fmt(s.rms_abs_deg)}"
        else:
            row += "".join(f" {_fmt(s.at_min.get(m))}" for m in (5, 10, 30, 60))
        row += f" {_pct(s.within_2sigma)} {_pct(s.within_3sigma)} {_fmt(s.t_to_1deg_s, nd=1)}"
        row += f" {_fmt(s.us_per_sample, nd=1)} {s.samples:>7d}"
        lines.append(row)
    return "\n".join(lines)


def drive_json(drive: Drive, results: list[MethodResult]) -> dict[str, object]:
    return {
        "scoring": drive.scoring,
        "protocol": drive.protocol,
        "seed": drive.seed,
        "gps_aided": {r.name: gps_aided(r.name) for r in results},
        "note": drive.note,
        "samples": len(drive.imu),
        "duration_s": round(float(drive.imu.t_s[-1] - drive.imu.t_s[0]), 3),
        "methods": {r.name: r.score.as_json() for r in results if r.score is not None},
        "skipped": {r.name: r.skipped for r in results if r.skipped},
    }


# Drives that are the same whatever the seed.
SEEDLESS_DRIVES = ("exact", "town")


@dataclass(frozen=True)
class Task:
    """One drive (on one seed) under each protocol."""

    drive: str
    seed: int | None
    protocols: tuple[str, ...]
    methods: tuple[str, ...]
    peers: tuple[str, ...]
    calibrate_mag: bool = True
    workdir: str | None = None


def tasks_for(
    drive_names: list[str],
    seeds: list[int],
    protocols: list[str],
    methods: list[str],
    peers: list[str],
    calibrate_mag: bool = True,
    workdir=None,
    skip: list[str] | None = None,
) -> list[Task]:
    """Simulated drives on every seed; the clean sanity drive on the first; the exact drive,
    the town drive and replay directories once."""
    from pathlib import Path

    out = []
    for name in drive_names:
        if name in SEEDLESS_DRIVES or Path(name).is_dir():
            run_seeds: list[int | None] = [None]
        elif name == "clean":
            run_seeds = [seeds[0] if seeds else None]
        else:
            run_seeds = list(seeds) or [None]
        skipped = {p.split("@")[0] for p in skip or [] if p.split("@", 1)[1] == name}
        for seed in run_seeds:
            out.append(
                Task(
                    name,
                    seed,
                    tuple(protocols),
                    tuple(methods),
                    tuple(p for p in peers if p not in skipped),
                    calibrate_mag,
                    None if workdir is None else str(workdir),
                )
            )
    return out


def run_task(task: Task, progress=None) -> tuple[Task, dict[str, dict], list[str], str | None]:
    """(task, {protocol: drive_json}, tables, reason it is unavailable or None)."""
    from pathlib import Path

    from gyrogate.errors import UsageError

    from .drives import get_drive, under_protocol

    label = task.drive if task.seed is None else f"{task.drive} seed {task.seed}"
    if progress:
        progress(f"{label}: loading")
    try:
        base = get_drive(
            task.drive,
            task.seed,
            None if task.workdir is None else Path(task.workdir),
            task.calibrate_mag,
        )
    except UsageError as exc:
        return task, {}, [], str(exc)
    out: dict[str, dict] = {}
    tables = []
    for protocol in task.protocols:
        if base.truth_heading_deg is None and protocol != "masked":
            # Without truth the reference is the GPS course: scoring a method against the
            # course it is fed would be circular.
            continue
        drive = under_protocol(base, protocol)
        results = run_drive(
            drive,
            list(task.methods),
            list(task.peers),
            (lambda lab, p=protocol: progress(f"{lab} ({p})")) if progress else None,
        )
        tables.append(format_table(drive, results))
        out[protocol] = drive_json(drive, results)
    return task, out, tables, None


def _run_task_quiet(task: Task):
    return run_task(task)


def run_tasks(tasks: list[Task], jobs: int = 1, progress=None, emit=print, done=None):
    """Run every task (in `jobs` processes when > 1); returns
    ({drive: {protocol: {seed: drive_json}}}, {drive: why unavailable}).
    done: optional callable(drives, unavailable) told after each task (partial reports)."""
    drives: dict[str, dict[str, dict[str, object]]] = {}
    unavailable: dict[str, str] = {}

    def collect(result) -> None:
        task, per_protocol, tables, why = result
        if why is not None:
            unavailable[task.drive] = why
            emit(f"== {task.drive}: not available: {why}\n")
            return
        for table in tables:
            emit(table + "\n")
        seed_key = "-" if task.seed is None else str(task.seed)
        name = "clean" if task.drive == "clean" else task.drive
        for protocol, js in per_protocol.items():
            drives.setdefault(name, {}).setdefault(protocol, {})[seed_key] = js
        if done is not None:
            done(drives, unavailable)

    if jobs <= 1:
        for task in tasks:
            collect(run_task(task, progress))
    else:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for result in pool.map(_run_task_quiet, tasks):
                collect(result)
    return drives, unavailable


def summarize(drives: dict[str, dict[str, dict[str, dict]]]) -> dict[str, object]:
    """Per drive and protocol, per method over the seeds: mean and worst RMS and max, the
    worst sigma coverage and the worst time to 1 deg."""

    def vals(rows, key):
        v = [r.get(key) for r in rows]
        return [x for x in v if x is not None]

    out: dict[str, object] = {}
    for name, per_protocol in drives.items():
        for protocol, per_seed in per_protocol.items():
            methods: dict[str, list[dict]] = {}
            for js in per_seed.values():
                for m, score in js["methods"].items():  # type: ignore[union-attr]
                    methods.setdefault(m, []).append(score)
            summary = {}
            for m, rows in methods.items():
                rms, mx = vals(rows, "rms_deg"), vals(rows, "max_deg")
                s: dict[str, object] = {
                    "seeds": len(rows),
                    "rms_mean_deg": _mean(rms),
                    "rms_worst_deg": max(rms) if rms else None,
                    "max_mean_deg": _mean(mx),
                    "max_worst_deg": max(mx) if mx else None,
                }
                for key in ("within_2sigma", "within_3sigma"):
                    v = vals(rows, key)
                    if v:
                        s[f"{key}_worst"] = min(v)
                t1 = [r.get("t_to_1deg_s") for r in rows if "t_to_1deg_s" in r]
                if t1:
                    s["t_to_1deg_worst_s"] = None if None in t1 else max(t1)
                summary[m] = s
            out.setdefault(name, {})[protocol] = summary  # type: ignore[union-attr]
    return out


def _mean(v: list[float]) -> float | None:
    return round(float(sum(v) / len(v)), 3) if v else None


# Column order of the README tables: ours, then the peers, then recorded estimates.
_TABLE_METHODS = ("raw", "static", "paper", "fused", "pyins", "vqf", "fusion", "madgwick", "vn100")


def _cell(s: dict | None) -> str:
    if not s or s.get("rms_mean_deg") is None:
        return ""
    return f"{s['rms_mean_deg']:.2f} ({s['rms_worst_deg']:.2f}) / {s['max_worst_deg']:.2f}"


def markdown_tables(report: dict) -> str:
    """The README's tables from a saved `gyrogate bench heading --out` report: per protocol,
    one row a method (whether it gets GPS), one column a drive, each cell RMS mean over the
    seeds (worst seed) / worst max, degrees; then the sigma coverage and start-up figures of
    the methods that report a sigma, and the fused-to-pyins RMS ratio seed by seed."""
    summary = report["summary"]
    drives = list(summary)
    gps_of: dict[str, bool] = {}
    for per_protocol in report["drives"].values():
        for per_seed in per_protocol.values():
            for js in per_seed.values():
                gps_of.update(js["gps_aided"])
    out = []
    for protocol in report["protocols"]:
        cols = [d for d in drives if protocol in summary[d]]
        if not cols:
            continue
        seeds = {d: summary[d][protocol].get("fused", {}).get("seeds", "") for d in cols}
        out.append(f"GPS {protocol}: RMS mean (worst seed) / worst max, deg")
        out.append("")
        out.append("| method | GPS | " + " | ".join(f"{d} ({seeds[d]})" for d in cols) + " |")
        out.append("|---|---|" + "---|" * len(cols))
        for m in _TABLE_METHODS:
            cells = [_cell(summary[d][protocol].get(m)) for d in cols]
            if any(cells):
                gps = "yes" if gps_of.get(m) else "no"
                out.append(f"| {m} | {gps} | " + " | ".join(cells) + " |")
        out.append("")
    out.append("Sigma and start-up: worst over the seeds of within 2 sigma / within 3 sigma (%),")
    out.append("time to 1 deg from a cold start (s)")
    out.append("")
    out.append("| drive | protocol | method | <= 2 sigma | <= 3 sigma | time to 1 deg |")
    out.append("|---|---|---|---|---|---|")
    for d in drives:
        for protocol, per_method in summary[d].items():
            for m in ("fused", "pyins"):
                s = per_method.get(m)
                if not s or "within_2sigma_worst" not in s:
                    continue
                t1 = s.get("t_to_1deg_worst_s")
                out.append(
                    f"| {d} | {protocol} | {m} | {100 * s['within_2sigma_worst']:.1f} | "
                    f"{100 * s['within_3sigma_worst']:.1f} | "
                    f"{'never' if t1 is None else f'{t1:.1f}'} |"
                )
    out.append("")
    out.append("fused RMS / pyins RMS, seed by seed (GPS masked)")
    out.append("")
    out.append("| drive | ratios | worst |")
    out.append("|---|---|---|")
    for d, per_protocol in report["drives"].items():
        ratios = []
        for js in per_protocol.get("masked", {}).values():
            ms = js["methods"]
            f, p = ms.get("fused", {}).get("rms_deg"), ms.get("pyins", {}).get("rms_deg")
            if f is not None and p:
                ratios.append(f / p)
        if ratios:
            out.append(f"| {d} | {', '.join(f'{r:.2f}' for r in ratios)} | {max(ratios):.2f} |")
    return "\n".join(out) + "\n"
