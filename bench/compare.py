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
from .heading import HeadingScore, in_windows, score_against_course, score_against_truth
from .peers import PEERS, PeerOptions, peer_available, run_peer


@dataclass
class MethodResult:
    """kind: "ours", "peer" or "recorded" (an estimate recorded by another system)."""

    name: str
    kind: str
    heading: HeadingSeries | None = None
    score: HeadingScore | None = None
    skipped: str | None = None


def score_series(drive: Drive, series: HeadingSeries) -> HeadingScore:
    if drive.truth_heading_deg is not None and drive.truth_t_s is not None:
        return score_against_truth(
            series.t_s, series.heading_deg, drive.truth_t_s, drive.truth_heading_deg
        )
    within = in_windows(drive.gps_ref.t_s, drive.windows) if drive.windows is not None else None
    return score_against_course(series.t_s, series.heading_deg, drive.gps_ref, within=within)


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
    opts = PeerOptions(drive.peer_declination_deg, drive.gyro_range_dps)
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


def format_table(drive: Drive, results: list[MethodResult]) -> str:
    """A plain text table of one drive's results."""
    course = drive.scoring != "truth"
    head = f"{'method':<10} {'kind':<8} {'rms':>7} {'max':>7}"
    head += (
        f" {'offset':>7} {'rms_abs':>7}"
        if course
        else "".join(f" {f'@{m}min':>7}" for m in (5, 10, 30, 60))
    )
    head += f" {'us/smp':>7} {'n':>7}"
    lines = [f"== {drive.name} ({drive.scoring}) {drive.note}".rstrip(), head]
    for r in results:
        if r.skipped or r.score is None:
            lines.append(f"{r.name:<10} {r.kind:<8} skipped: {r.skipped}")
            continue
        s = r.score
        row = f"{r.name:<10} {r.kind:<8} {_fmt(s.rms_deg)} {_fmt(s.max_deg)}"
        if course:
            row += f" {_fmt(s.offset_deg)} {_fmt(s.rms_abs_deg)}"
        else:
            row += "".join(f" {_fmt(s.at_min.get(m))}" for m in (5, 10, 30, 60))
        row += f" {_fmt(s.us_per_sample, nd=1)} {s.samples:>7d}"
        lines.append(row)
    return "\n".join(lines)


def drive_json(drive: Drive, results: list[MethodResult]) -> dict[str, object]:
    return {
        "scoring": drive.scoring,
        "note": drive.note,
        "samples": len(drive.imu),
        "duration_s": round(float(drive.imu.t_s[-1] - drive.imu.t_s[0]), 3),
        "methods": {r.name: r.score.as_json() for r in results if r.score is not None},
        "skipped": {r.name: r.skipped for r in results if r.skipped},
    }
