"""`gyrogate bench onair`: records and payload per driven hour, and what the fleet can rebuild.

For each simulated drive (scenario, seed): the drive goes through the daemon's own pipeline
(gyrogate.daemon.pipeline.Pipeline: the fused estimator in 40-frame blocks with the
scenario's declination and field, one candidate record per second of sensor time) and record
policy (gyrogate.daemon.record_policy.RecordSelector), which picks the ones to keep. The kept
ones, numbered as the store numbers them, go through the CBOR batch codec (gyrogate.wire_cbor)
in messages of `records_per_message`, and everything scored is rebuilt from the *decoded*
batches, so the quantisation is part of the figure.

Figures (per drive):
- `records_per_driven_hour`: kept records over driving time (truth speed >= 1 m/s);
- `json_1hz_bytes_per_driven_hour`: every candidate as the JSON of uplink.wire (a batch of
  one record per message, payload only); `cbor_bytes_per_driven_hour`: the kept records as
  CBOR batches of `records_per_message` (payload only: no MQTT, TCP or TLS framing);
- `messages_per_driven_hour_by_hold_s`: the messages the pump would make of the kept records
  live, each allowed to wait that many seconds (uplink.pump.max_batch_age_s) for others,
  at most LIVE_BATCH_RECORDS a message (held_messages); every message costs its framing on
  the air (uplink/README.md "On the air");
- `heading_rebuilt_within_5deg`, `_within_10deg`: the heading interpolated in time between
  kept records (the shorter way round; held after the last) against the true heading, as
  fractions of driving time (truth sampled at 10 Hz);
- `track_rebuilt_max_m`, `_p99_m`: distance from each true position (10 Hz, while driving) to
  the polyline through the kept records' positions (the segment bracketing that time and its
  two neighbours, so a lap does not match another lap). The same figures for the 1 Hz records
  (`*_1hz`) say what GPS noise and outages cost on their own; `track_sampling_max_m` draws
  the kept records' track through the true positions at their times, so it is what the
  choice of records costs without the GPS's errors.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np

from gyrogate.daemon.record_policy import RecordPolicySettings, RecordSelector
from gyrogate.estimator.angles import angle_diff_deg
from gyrogate.records import GpsSeries, HeadingRecord, ImuSeries
from gyrogate.wire_cbor import decode_batch, encode_batch

DRIVING_SPEED_MPS = 1.0
SCORE_RATE_HZ = 10.0
DEFAULT_DRIVES = ("paper10", "city30")
# The defaults were tuned on each scenario's own seed (paper10 2011, city30 30: seed None
# here) and are reported on scored seeds never used for tuning (bench.drives.SCORED_SEEDS).
SCORED_SEEDS = (101, 102, 103)
RECORDS_PER_MESSAGE = 10
# Holds (uplink.pump.max_batch_age_s) at which messages per driven hour are counted, and the
# most records the pump puts in one live batch (batch_max_bytes 2048 // LIVE_RECORD_BYTES).
HOLDS_S = (0.0, 2.0, 3.0, 4.0, 8.0, 30.0)
LIVE_BATCH_RECORDS = 6


@dataclasses.dataclass
class PreparedDrive:
    """What a policy is scored on: the candidates and the truth, computed once per drive."""

    name: str
    seed: int | None
    records: list[HeadingRecord]
    truth_t_s: np.ndarray
    truth_heading_deg: np.ndarray
    truth_lat_deg: np.ndarray
    truth_lon_deg: np.ndarray
    driving: np.ndarray  # bool per truth sample


class _CandidateLog(RecordSelector):
    """The daemon's selector, also keeping every candidate it was offered (the 1 Hz baseline)."""

    def __init__(self, settings: RecordPolicySettings) -> None:
        super().__init__(settings)
        self.offered: list[HeadingRecord] = []

    def select(self, candidates: list) -> list:
        self.offered.extend(candidates)
        return super().select(candidates)


def run_pipeline(
    imu: ImuSeries,
    gps: GpsSeries,
    context,
    settings: RecordPolicySettings | None = None,
    vehicle: str = "car-001",
    block_frames: int = 40,
    estimator=None,
) -> tuple[list[HeadingRecord], list[HeadingRecord]]:
    """A drive through the daemon's daemon.pipeline.Pipeline (`estimator`, by default the
    fused one with `context`; the daemon's defaults) in blocks of `block_frames`, each fix
    handed in before the block that follows it: (every candidate, the records the policy
    kept). Seq numbers as the store gives them: 1, 2, ... in saving order, each list on its
    own."""
    from gyrogate.daemon.pipeline import Pipeline
    from gyrogate.drivers.adis16405.mounting import Mounting
    from gyrogate.estimator.api import make_estimator
    from gyrogate.records import GpsFix

    log = _CandidateLog(settings or RecordPolicySettings())
    pipe = Pipeline(
        estimator or make_estimator("fused", context),
        gyro_range_dps=300,
        mounting=Mounting.parse(["+x", "+y", "+z"]),  # add_imu: never decoded
        vehicle=vehicle,
        method="fused",
        selector=log,
    )
    kept: list[HeadingRecord] = []
    fi = 0
    for start in range(0, len(imu), block_frames):
        block = imu.slice(start, start + block_frames)
        t_end = float(block.t_s[-1])
        while fi < len(gps) and gps.t_s[fi] <= t_end:
            pipe.add_fix(
                GpsFix(
                    float(gps.t_s[fi]),
                    float(gps.lat_deg[fi]),
                    float(gps.lon_deg[fi]),
                    math.nan,
                    float(gps.speed_mps[fi]),
                    float(gps.cog_deg[fi]),
                    bool(gps.valid[fi]),
                )
            )
            fi += 1
        kept.extend(pipe.add_imu(block))
    kept.extend(pipe.advance(final=True))

    def numbered(records: list[HeadingRecord]) -> list[HeadingRecord]:
        return [dataclasses.replace(r, seq=i) for i, r in enumerate(records, 1)]

    return numbered(log.offered), numbered(kept)


def prepare_drive(name: str, seed: int | None) -> PreparedDrive:
    from gyrogate.bench.drives import sim_drive
    from gyrogate.estimator.api import EstimatorContext
    from gyrogate.sim.world import World

    drive = sim_drive(name, seed)
    context = EstimatorContext(
        declination_deg=drive.declination_deg,
        mag_field_gauss=drive.mag_field_gauss,
        mag_dip_deg=drive.mag_dip_deg,
    )
    records, _ = run_pipeline(drive.imu, drive.gps_fed, context)
    # The true position is not in bench.drives' Drive: the world gives it.
    world = World.from_scenario(name, seed=seed)
    tt = drive.truth_t_s
    step = max(1, round((len(tt) - 1) / (tt[-1] - tt[0]) / SCORE_RATE_HZ))
    sel = slice(None, None, step)
    cols = world.truth.at(drive.truth_t_s[sel], ["lat_deg", "lon_deg", "speed_mps"])
    return PreparedDrive(
        name,
        drive.seed,
        records,
        drive.truth_t_s[sel],
        drive.truth_heading_deg[sel],
        cols[:, 0],
        cols[:, 1],
        cols[:, 2] >= DRIVING_SPEED_MPS,
    )


def apply_policy(records: list[HeadingRecord], settings: RecordPolicySettings) -> list[int]:
    """Indices of the candidates the daemon's RecordSelector keeps under `settings`, in
    order (the pipeline's candidates do not depend on the policy: one run scores many)."""
    index = {id(r): i for i, r in enumerate(records)}
    return [index[id(r)] for r in RecordSelector(settings).select(records)]


def held_messages(t_s: list[float], hold_s: float, max_records: int = LIVE_BATCH_RECORDS) -> int:
    """How many messages the pump makes of live records saved at sensor times `t_s` when
    each may wait `hold_s` for others: a message goes `hold_s` after its first record or
    when it holds `max_records` (uplink.pump `_live_due`; the link's own delays aside)."""
    n = i = 0
    while i < len(t_s):
        first, k = t_s[i], 0
        while i < len(t_s) and t_s[i] - first <= hold_s and k < max_records:
            i += 1
            k += 1
        n += 1
    return n


def _enu_m(lat: np.ndarray, lon: np.ndarray, lat0: float, lon0: float) -> np.ndarray:
    r = 6_371_008.8
    e = np.radians(lon - lon0) * r * math.cos(math.radians(lat0))
    n = np.radians(lat - lat0) * r
    return np.column_stack([e, n])


def _point_segment_m(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    len2 = np.einsum("ij,ij->i", ab, ab)
    u = np.where(len2 > 0, np.einsum("ij,ij->i", p - a, ab) / np.where(len2 > 0, len2, 1), 0)
    u = np.clip(u, 0.0, 1.0)
    return np.linalg.norm(p - (a + u[:, None] * ab), axis=1)


def rebuild_scores(
    prepared: PreparedDrive, decoded: list[dict], t_offset_s: float = 0.0
) -> dict[str, float]:
    """Heading and track of the decoded records against the truth, over driving time.
    t_offset_s: what was added to the drive's times before sending (Unix time on the air)."""
    from gyrogate.record_rules import parse_time

    t = np.array([parse_time(r["t"]) - t_offset_s for r in decoded])
    h = np.array([math.nan if r["heading_deg"] is None else r["heading_deg"] for r in decoded])
    ok = np.isfinite(h)
    hu = np.degrees(np.unwrap(np.radians(h[ok])))
    tt = prepared.truth_t_s
    scored = prepared.driving & (tt >= t[0])
    rebuilt = np.interp(tt, t[ok], hu)
    err = np.abs(angle_diff_deg(rebuilt, prepared.truth_heading_deg))[scored]
    out = {
        "heading_rebuilt_within_5deg": round(float(np.mean(err <= 5.0)), 4),
        "heading_rebuilt_within_10deg": round(float(np.mean(err <= 10.0)), 4),
        "heading_rebuilt_max_deg": round(float(err.max()), 2),
    }
    pos = [(ti, r["lat"], r["lon"]) for ti, r in zip(t, decoded, strict=True) if r["gps_ok"]]
    pt = np.array([p[0] for p in pos])
    lat, lon = np.array([p[1] for p in pos]), np.array([p[2] for p in pos])
    best = _track_error_m(prepared, pt, lat, lon)
    out["track_rebuilt_max_m"] = round(float(best.max()), 1)
    out["track_rebuilt_p99_m"] = round(float(np.percentile(best, 99)), 1)
    # The same track through the true positions at the records' times: what the choice of
    # records costs alone, without the GPS's own errors (multipath, latency).
    lat = np.interp(pt, tt, prepared.truth_lat_deg)
    lon = np.interp(pt, tt, prepared.truth_lon_deg)
    out["track_sampling_max_m"] = round(float(_track_error_m(prepared, pt, lat, lon).max()), 1)
    return out


def _track_error_m(
    prepared: PreparedDrive, pt: np.ndarray, lat: np.ndarray, lon: np.ndarray
) -> np.ndarray:
    """Distance of each true position (while driving, inside the records' span) to the
    polyline through (lat, lon) at times pt: the segment bracketing its time and the two
    next to it."""
    tt = prepared.truth_t_s
    lat0, lon0 = float(prepared.truth_lat_deg[0]), float(prepared.truth_lon_deg[0])
    xy = _enu_m(lat, lon, lat0, lon0)
    truth_xy = _enu_m(prepared.truth_lat_deg, prepared.truth_lon_deg, lat0, lon0)
    sel = prepared.driving & (tt >= pt[0]) & (tt <= pt[-1])
    p = truth_xy[sel]
    k = np.clip(np.searchsorted(pt, tt[sel], side="right") - 1, 0, len(pt) - 2)
    best = np.full(len(p), np.inf)
    for off in (-1, 0, 1):
        j = np.clip(k + off, 0, len(pt) - 2)
        best = np.minimum(best, _point_segment_m(p, xy[j], xy[j + 1]))
    return best


def driven_hours(prepared: PreparedDrive) -> float:
    """Hours of the drive with the car moving (truth speed >= DRIVING_SPEED_MPS)."""
    span_s = prepared.truth_t_s[-1] - prepared.truth_t_s[0]
    return float(np.mean(prepared.driving)) * span_s / 3600.0


def score_policy(
    prepared: PreparedDrive,
    settings: RecordPolicySettings,
    records_per_message: int = RECORDS_PER_MESSAGE,
) -> dict[str, Any]:
    """The figures of one drive under one policy (see the module's docstring)."""
    from gyrogate.uplink.wire import encode_record

    records = prepared.records
    driving_h = driven_hours(prepared)
    kept = apply_policy(records, settings)
    # The store numbers only what it saves: consecutive seqs, as the daemon sends them.
    wires = [dataclasses.replace(records[i], seq=n).to_wire() for n, i in enumerate(kept, 1)]
    batches = [
        encode_batch(wires[i : i + records_per_message])
        for i in range(0, len(wires), records_per_message)
    ]
    decoded = [r for b in batches for r in decode_batch(b)]
    all_wires = [r.to_wire() for r in records]
    json_bytes = sum(len(encode_record(r)) for r in records)
    cbor_bytes = sum(len(b) for b in batches)
    out: dict[str, Any] = {
        "driven_h": round(driving_h, 3),
        "candidates": len(records),
        "records": len(kept),
        "records_per_driven_hour": round(len(kept) / driving_h, 1),
        "records_per_message": records_per_message,
        "json_1hz_bytes_per_driven_hour": round(json_bytes / driving_h),
        "cbor_bytes_per_driven_hour": round(cbor_bytes / driving_h),
        "cbor_bytes_per_record": round(cbor_bytes / len(kept), 1),
        "cbor_1hz_bytes_per_driven_hour": round(
            sum(
                len(encode_batch(all_wires[i : i + records_per_message]))
                for i in range(0, len(all_wires), records_per_message)
            )
            / driving_h
        ),
    }
    kept_t_s = [records[i].t_unix_s for i in kept]
    out["messages_per_driven_hour_by_hold_s"] = {
        f"{h:g}": round(held_messages(kept_t_s, h) / driving_h, 1) for h in HOLDS_S
    }
    out.update(rebuild_scores(prepared, decoded))
    base = rebuild_scores(prepared, all_wires)
    out.update({f"{k}_1hz": v for k, v in base.items()})
    return out


def run_onair_bench(
    drives: tuple[str, ...] = DEFAULT_DRIVES,
    seeds: tuple[int | None, ...] = (None, *SCORED_SEEDS),
    settings: RecordPolicySettings | None = None,
    records_per_message: int = RECORDS_PER_MESSAGE,
    progress=None,
) -> dict[str, Any]:
    """The report: per drive and seed (None: the scenario's own, the tuning seed), and a
    summary over the scored seeds."""
    settings = settings or RecordPolicySettings()
    runs = []
    for name in drives:
        for seed in seeds:
            if progress:
                progress(f"{name} seed {'(its own)' if seed is None else seed}")
            prepared = prepare_drive(name, seed)
            row = {"drive": name, "seed": prepared.seed, "tuning": seed is None}
            row.update(score_policy(prepared, settings, records_per_message))
            runs.append(row)
    return {
        "bench": "onair",
        "policy": dataclasses.asdict(settings),
        "records_per_message": records_per_message,
        "runs": runs,
        "summary": summarize(runs),
    }


def summarize(runs: list[dict]) -> dict[str, Any]:
    """Over the scored (not tuning) runs: the worst heading and track figures, the mean rates."""
    scored = [r for r in runs if not r["tuning"]] or runs
    if not scored:
        return {}
    return {
        "runs": len(scored),
        "records_per_driven_hour_mean": round(
            float(np.mean([r["records_per_driven_hour"] for r in scored])), 1
        ),
        "json_1hz_bytes_per_driven_hour_mean": round(
            float(np.mean([r["json_1hz_bytes_per_driven_hour"] for r in scored]))
        ),
        "cbor_bytes_per_driven_hour_mean": round(
            float(np.mean([r["cbor_bytes_per_driven_hour"] for r in scored]))
        ),
        "cbor_bytes_per_driven_hour_max": max(r["cbor_bytes_per_driven_hour"] for r in scored),
        "heading_rebuilt_within_5deg_min": min(r["heading_rebuilt_within_5deg"] for r in scored),
        "heading_rebuilt_within_10deg_min": min(r["heading_rebuilt_within_10deg"] for r in scored),
        "track_rebuilt_max_m": max(r["track_rebuilt_max_m"] for r in scored),
        "track_rebuilt_max_m_1hz": max(r["track_rebuilt_max_m_1hz"] for r in scored),
        "track_sampling_max_m": max(r["track_sampling_max_m"] for r in scored),
    }


def format_report(report: dict) -> str:
    cols = (
        ("drive", "drive"),
        ("seed", "seed"),
        ("records_per_driven_hour", "rec/h"),
        ("json_1hz_bytes_per_driven_hour", "json1Hz B/h"),
        ("cbor_bytes_per_driven_hour", "cbor B/h"),
        ("heading_rebuilt_within_5deg", "<=5deg"),
        ("heading_rebuilt_within_10deg", "<=10deg"),
        ("heading_rebuilt_within_5deg_1hz", "<=5deg 1Hz"),
        ("track_rebuilt_max_m", "track max m"),
        ("track_rebuilt_max_m_1hz", "1Hz max m"),
        ("track_sampling_max_m", "sampling m"),
    )
    lines = ["  ".join(h for _, h in cols)]
    for r in report["runs"]:
        lines.append(
            "  ".join(str(r[k]) + ("*" if k == "seed" and r["tuning"] else "") for k, _ in cols)
        )
    lines.append("(* tuning seed)  summary over scored seeds: " + json.dumps(report["summary"]))
    return "\n".join(lines)
