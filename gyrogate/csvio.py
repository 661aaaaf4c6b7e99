"""The replay CSV formats of docs/design.md ("Interfaces the outside world relies on").

imu.csv      t,gx,gy,gz,ax,ay,az,mx,my,mz     (empty mx,my,mz: magnetometer lost)
gps.csv      t,lat,lon,speed_mps,cog_deg,valid
heading.csv  t,heading_deg,pitch_deg,roll_deg,bias_x_dps,bias_y_dps,bias_z_dps[,more...]
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from gyrogate.errors import UsageError
from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

IMU_COLUMNS = ("t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz")
GPS_COLUMNS = ("t", "lat", "lon", "speed_mps", "cog_deg", "valid")
HEADING_COLUMNS = (
    "t",
    "heading_deg",
    "pitch_deg",
    "roll_deg",
    "bias_x_dps",
    "bias_y_dps",
    "bias_z_dps",
)


def read_table(path: str | Path, required: Sequence[str]) -> dict[str, np.ndarray]:
    """Read a CSV with a header row into float columns (empty fields become NaN).

    Raises UsageError naming the file and line for a missing column or a non-numeric field.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UsageError(f"{path}: no such file") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise UsageError(f"{path}: empty file, expected a header row") from None
    missing = [c for c in required if c not in header]
    if missing:
        raise UsageError(f"{path}: missing column(s) {', '.join(missing)} in header {header}")
    rows = [r for r in reader if r]
    width = len(header)
    out = np.full((len(rows), width), np.nan)
    for i, row in enumerate(rows):
        if len(row) != width:
            raise UsageError(f"{path}:{i + 2}: {len(row)} fields, header has {width}")
        for j, field in enumerate(row):
            field = field.strip()
            if field:
                try:
                    out[i, j] = float(field)
                except ValueError:
                    raise UsageError(
                        f"{path}:{i + 2}: column {header[j]}: {field!r} is not a number"
                    ) from None
    return {name: out[:, j] for j, name in enumerate(header)}


def _check_time(path: Path, t: np.ndarray) -> None:
    if np.isnan(t).any():
        raise UsageError(f"{path}: empty time field at line {int(np.isnan(t).argmax()) + 2}")
    if len(t) > 1 and (np.diff(t) < 0).any():
        bad = int((np.diff(t) < 0).argmax()) + 3
        raise UsageError(f"{path}:{bad}: time goes backwards")


def read_imu_csv(path: str | Path) -> ImuSeries:
    cols = read_table(path, IMU_COLUMNS)
    _check_time(Path(path), cols["t"])
    return ImuSeries(
        t_s=cols["t"],
        gyro_dps=np.column_stack([cols["gx"], cols["gy"], cols["gz"]]),
        accel_g=np.column_stack([cols["ax"], cols["ay"], cols["az"]]),
        mag_gauss=np.column_stack([cols["mx"], cols["my"], cols["mz"]]),
    )


def read_gps_csv(path: str | Path) -> GpsSeries:
    cols = read_table(path, GPS_COLUMNS)
    _check_time(Path(path), cols["t"])
    valid = np.nan_to_num(cols["valid"]) != 0
    return GpsSeries(
        t_s=cols["t"],
        lat_deg=cols["lat"],
        lon_deg=cols["lon"],
        speed_mps=cols["speed_mps"],
        cog_deg=cols["cog_deg"],
        valid=valid,
    )


def write_columns(
    path: str | Path, columns: Mapping[str, np.ndarray], formats: Mapping[str, str]
) -> None:
    """Write equal-length columns with a header; NaN becomes an empty field."""
    path = Path(path)
    names = list(columns)
    table = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    row_fmt = ",".join("%" + formats.get(n, ".6f") for n in names) + "\n"
    has_nan = bool(np.isnan(table).any())
    with path.open("w", encoding="utf-8", newline="") as fh:
        fh.write(",".join(names) + "\n")
        for start in range(0, len(table), 10_000):
            chunk = "".join(row_fmt % tuple(row) for row in table[start : start + 10_000].tolist())
            # A formatted number never contains "nan" except as the whole field.
            fh.write(chunk.replace("nan", "") if has_nan else chunk)


def write_imu_csv(path: str | Path, imu: ImuSeries) -> None:
    cols = {"t": imu.t_s}
    for i, axis in enumerate("xyz"):
        cols[f"g{axis}"] = imu.gyro_dps[:, i]
    for i, axis in enumerate("xyz"):
        cols[f"a{axis}"] = imu.accel_g[:, i]
    for i, axis in enumerate("xyz"):
        cols[f"m{axis}"] = imu.mag_gauss[:, i]
    write_columns(path, cols, {"t": ".6f", **{c: ".6f" for c in IMU_COLUMNS[1:]}})


def write_gps_csv(path: str | Path, gps: GpsSeries) -> None:
    cols = {
        "t": gps.t_s,
        "lat": gps.lat_deg,
        "lon": gps.lon_deg,
        "speed_mps": gps.speed_mps,
        "cog_deg": gps.cog_deg,
        "valid": gps.valid.astype(float),
    }
    write_columns(
        path,
        cols,
        {
            "t": ".3f",
            "lat": ".8f",
            "lon": ".8f",
            "speed_mps": ".3f",
            "cog_deg": ".2f",
            "valid": ".0f",
        },
    )


def write_heading_csv(
    path: str | Path, heading: HeadingSeries, extra: Mapping[str, np.ndarray] | None = None
) -> None:
    cols = {
        "t": heading.t_s,
        "heading_deg": heading.heading_deg,
        "pitch_deg": heading.pitch_deg,
        "roll_deg": heading.roll_deg,
        "bias_x_dps": heading.bias_dps[:, 0],
        "bias_y_dps": heading.bias_dps[:, 1],
        "bias_z_dps": heading.bias_dps[:, 2],
        "heading_sigma_deg": heading.heading_sigma_deg,
        **(extra or {}),
    }
    write_columns(path, cols, {"t": ".6f"})


def read_heading_csv(path: str | Path) -> HeadingSeries:
    cols = read_table(path, HEADING_COLUMNS)
    sigma = cols.get("heading_sigma_deg", np.full(len(cols["t"]), np.nan))
    return HeadingSeries(
        t_s=cols["t"],
        heading_deg=cols["heading_deg"],
        pitch_deg=cols["pitch_deg"],
        roll_deg=cols["roll_deg"],
        bias_dps=np.column_stack([cols["bias_x_dps"], cols["bias_y_dps"], cols["bias_z_dps"]]),
        heading_sigma_deg=sigma,
    )
