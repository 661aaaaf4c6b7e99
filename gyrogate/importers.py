"""Bring recordings from other systems into the replay format of docs/design.md.

VectorNav VN-100 car drive (two CSV files on one clock, `stamp` in Unix seconds):

- `*_imu.csv` (~40 Hz): seq,stamp,elapsed_time,yaw,pitch,roll (degrees, the VN-100's own onboard
  attitude), mag_x..z (gauss), accel_x..z (m/s^2, body x forward, y right, z down, so about
  -9.8 on z at rest), gyro_x..z (rad/s). Converted to deg/s, g and gauss; the frame is already FRD.
- `*_gps.csv` (1 Hz): GGA fixes only (latitude, longitude, fix_quality, and the raw sentence in
  `gpgga_read`). There is no speed or course in GGA, so both are derived from successive fixes.

Outputs in the target directory: `imu.csv`, `gps.csv` (gyrogate.csvio formats) and `vn100.csv`
(t,heading_deg,pitch_deg,roll_deg: the VN-100's own yaw, pitch and roll, kept apart from the
replay input because it is a peer's estimate, not a sensor reading).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gyrogate.csvio import write_columns, write_gps_csv, write_imu_csv
from gyrogate.errors import UsageError
from gyrogate.log import get_logger
from gyrogate.records import GpsSeries, ImuSeries

STANDARD_GRAVITY_MPS2 = 9.80665
EARTH_RADIUS_M = 6_371_008.8

VN100_IMU_COLUMNS = (
    "stamp",
    "yaw",
    "pitch",
    "roll",
    "mag_x",
    "mag_y",
    "mag_z",
    "accel_x",
    "accel_y",
    "accel_z",
    "gyro_x",
    "gyro_y",
    "gyro_z",
)
VN100_GPS_COLUMNS = ("stamp", "latitude", "longitude")

# Two fixes further apart than this (s) are a gap, not one epoch: no velocity across it.
MAX_FIX_GAP_S = 2.5
# Chords shorter than this (m) are below GGA's 0.0001' (~0.19 m) resolution: the course is
# held from the previous fix instead of reporting the direction of quantisation noise.
MIN_COURSE_CHORD_M = 0.25

log = get_logger(__name__)


@dataclass(frozen=True)
class PeerAttitude:
    """Another system's attitude estimate per sample: heading clockwise from its own north."""

    t_s: np.ndarray
    heading_deg: np.ndarray
    pitch_deg: np.ndarray
    roll_deg: np.ndarray


@dataclass(frozen=True)
class ImportSummary:
    imu_samples: int
    gps_fixes: int
    gps_valid: int
    skipped_imu_rows: int
    skipped_gps_rows: int
    imu_rate_hz: float
    duration_s: float


def _read_rows(path: Path, required: tuple[str, ...]) -> tuple[list[dict[str, str]], list[str]]:
    try:
        fh = path.open(encoding="utf-8", newline="")
    except FileNotFoundError:
        raise UsageError(f"{path}: no such file") from None
    with fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in required if c not in header]
        if missing:
            raise UsageError(f"{path}: missing column(s) {', '.join(missing)} in header {header}")
        reader.fieldnames = header
        return list(reader), header


def _floats(row: dict[str, str], names: tuple[str, ...]) -> list[float] | None:
    try:
        values = [float(row[n]) for n in names]
    except (TypeError, ValueError):
        return None
    return values if all(math.isfinite(v) for v in values) else None


def read_vn100_imu(path: str | Path) -> tuple[ImuSeries, PeerAttitude, int]:
    """Read a VN-100 `*_imu.csv`: (IMU in the units of docs/design.md, the VN-100's own
    attitude, rows skipped). Rows with a missing or non-numeric field, or whose stamp does not
    increase, are skipped, counted and logged once."""
    path = Path(path)
    rows, _ = _read_rows(path, VN100_IMU_COLUMNS)
    data: list[list[float]] = []
    skipped = 0
    first_bad: int | None = None
    for i, row in enumerate(rows):
        values = _floats(row, VN100_IMU_COLUMNS)
        if values is None or (data and values[0] <= data[-1][0]):
            skipped += 1
            first_bad = i + 2 if first_bad is None else first_bad
            continue
        data.append(values)
    if skipped:
        log.warning("vn100_imu_rows_skipped", file=str(path), count=skipped, first_line=first_bad)
    if len(data) < 2:
        raise UsageError(f"{path}: fewer than 2 usable IMU rows")
    a = np.asarray(data)
    imu = ImuSeries(
        t_s=a[:, 0],
        gyro_dps=np.degrees(a[:, 10:13]),
        accel_g=a[:, 7:10] / STANDARD_GRAVITY_MPS2,
        mag_gauss=a[:, 4:7].copy(),
    )
    peer = PeerAttitude(
        t_s=a[:, 0],
        heading_deg=np.mod(a[:, 1], 360.0),
        pitch_deg=a[:, 2].copy(),
        roll_deg=a[:, 3].copy(),
    )
    return imu, peer, skipped


def _gga_fix_quality(sentence: str) -> int | None:
    """Field 6 of a $GPGGA sentence (0 = no fix), None when the sentence is unreadable."""
    fields = sentence.split("*")[0].split(",")
    if len(fields) < 7 or not fields[0].endswith("GGA"):
        return None
    try:
        return int(fields[6])
    except ValueError:
        return None


def _fix_valid(row: dict[str, str]) -> bool:
    quality = (row.get("fix_quality") or "").strip()
    if quality:
        try:
            return int(float(quality)) > 0
        except ValueError:
            pass
    # In the lab's recordings fix_quality is often empty; the raw GGA sentence still has it.
    parsed = _gga_fix_quality(row.get("gpgga_read") or "")
    return bool(parsed)


def course_from_positions(
    t_s: np.ndarray, lat_deg: np.ndarray, lon_deg: np.ndarray, valid: np.ndarray
) -> GpsSeries:
    """Speed and course over ground from successive position fixes.

    One output row per pair of consecutive fixes, stamped at the midpoint of the two fix times
    with the midpoint position: the chord's velocity is the mean velocity over that interval, so
    it belongs to the interval's middle, not to either end (stamping it at the later fix would
    make it 0.5 s late at 1 Hz, 10 degrees in a 20 deg/s turn). Course is clockwise from true
    north on a local tangent plane (not UTM grid north, which in Boston is ~1.4 degrees off).
    A pair is valid only if both fixes are and they are at most MAX_FIX_GAP_S apart. Below
    MIN_COURSE_CHORD_M of travel the course is held from the last valid pair (as receivers do).
    """
    t = np.asarray(t_s, dtype=float)
    lat = np.asarray(lat_deg, dtype=float)
    lon = np.asarray(lon_deg, dtype=float)
    ok = np.asarray(valid, dtype=bool)
    if len(t) < 2:
        return GpsSeries.empty()
    dt = np.diff(t)
    lat_mid = 0.5 * (lat[1:] + lat[:-1])
    lon_mid = 0.5 * (lon[1:] + lon[:-1])
    north_m = np.radians(np.diff(lat)) * EARTH_RADIUS_M
    east_m = np.radians(np.diff(lon)) * EARTH_RADIUS_M * np.cos(np.radians(lat_mid))
    chord_m = np.hypot(north_m, east_m)
    pair_ok = ok[1:] & ok[:-1] & (dt > 0) & (dt <= MAX_FIX_GAP_S) & np.isfinite(chord_m)
    with np.errstate(invalid="ignore", divide="ignore"):
        speed = np.where(pair_ok, chord_m / dt, np.nan)
    cog = np.full(len(dt), np.nan)
    last = 0.0
    for i in range(len(dt)):
        if pair_ok[i] and chord_m[i] >= MIN_COURSE_CHORD_M:
            last = math.degrees(math.atan2(east_m[i], north_m[i])) % 360.0
        if pair_ok[i]:
            cog[i] = last
    return GpsSeries(
        t_s=0.5 * (t[1:] + t[:-1]),
        lat_deg=np.where(pair_ok, lat_mid, np.nan),
        lon_deg=np.where(pair_ok, lon_mid, np.nan),
        speed_mps=speed,
        cog_deg=cog,
        valid=pair_ok,
    )


def read_vn100_gps(path: str | Path) -> tuple[GpsSeries, int]:
    """Read a VN-100 drive's `*_gps.csv` (GGA at 1 Hz): (derived fixes, rows skipped)."""
    path = Path(path)
    rows, _ = _read_rows(path, VN100_GPS_COLUMNS)
    t: list[float] = []
    lat: list[float] = []
    lon: list[float] = []
    valid: list[bool] = []
    skipped = 0
    for row in rows:
        values = _floats(row, ("stamp",))
        if values is None or (t and values[0] <= t[-1]):
            skipped += 1
            continue
        pos = _floats(row, ("latitude", "longitude"))
        t.append(values[0])
        lat.append(pos[0] if pos else math.nan)
        lon.append(pos[1] if pos else math.nan)
        valid.append(pos is not None and _fix_valid(row))
    if skipped:
        log.warning("vn100_gps_rows_skipped", file=str(path), count=skipped)
    fixes = course_from_positions(np.array(t), np.array(lat), np.array(lon), np.array(valid))
    return fixes, skipped


def write_peer_csv(path: str | Path, peer: PeerAttitude) -> None:
    write_columns(
        path,
        {
            "t": peer.t_s,
            "heading_deg": peer.heading_deg,
            "pitch_deg": peer.pitch_deg,
            "roll_deg": peer.roll_deg,
        },
        {"t": ".6f", "heading_deg": ".3f", "pitch_deg": ".3f", "roll_deg": ".3f"},
    )


def import_vn100(imu_path: str | Path, gps_path: str | Path, out_dir: str | Path) -> ImportSummary:
    """Convert one VN-100 drive into out_dir/imu.csv, gps.csv and vn100.csv."""
    imu, peer, skipped_imu = read_vn100_imu(imu_path)
    gps, skipped_gps = read_vn100_gps(gps_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_imu_csv(out / "imu.csv", imu)
    write_gps_csv(out / "gps.csv", gps)
    write_peer_csv(out / "vn100.csv", peer)
    duration = float(imu.t_s[-1] - imu.t_s[0])
    return ImportSummary(
        imu_samples=len(imu),
        gps_fixes=len(gps),
        gps_valid=int(gps.valid.sum()),
        skipped_imu_rows=skipped_imu,
        skipped_gps_rows=skipped_gps,
        imu_rate_hz=float(1.0 / np.median(np.diff(imu.t_s))),
        duration_s=duration,
    )
