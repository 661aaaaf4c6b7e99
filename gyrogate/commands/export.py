"""`gyrogate export`: a recording as imu.csv + gps.csv (t: UTC Unix s), decoded from the
raw words with the configuration each block was recorded with (gyro range, mounting)."""

from __future__ import annotations

import argparse
from pathlib import Path

from gyrogate.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "export",
        help="a recording as imu.csv + gps.csv",
        description="Decode a data directory's raw blocks (checksums verified; unreadable "
        "frames dropped) to imu.csv and its fixes to gps.csv, the replay format.",
    )
    parser.add_argument("--data-dir", required=True, help="the daemon's data directory")
    parser.add_argument("--out", required=True, help="directory to write imu.csv, gps.csv to")
    parser.set_defaults(func=_export)


def _export(args: argparse.Namespace) -> int:
    from gyrogate.csvio import write_gps_csv, write_imu_csv
    from gyrogate.storage.recording import load_recording

    out = Path(args.out)
    try:
        imu, gps = load_recording(args.data_dir)
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    write_imu_csv(out / "imu.csv", imu)
    write_gps_csv(out / "gps.csv", gps)
    span = f"{imu.t_s[-1] - imu.t_s[0]:.1f} s" if len(imu) else "empty"
    print(f"exported {len(imu)} IMU samples ({span}) and {len(gps)} fixes to {out}")
    return 0
