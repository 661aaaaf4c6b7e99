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
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--data-dir", help="the daemon's data directory")
    where.add_argument(
        "--db",
        help="a database file instead, e.g. one the daemon set aside as corrupt "
        "(gyrogate.db.corrupt-<time>): every readable block is exported",
    )
    parser.add_argument("--out", required=True, help="directory to write imu.csv, gps.csv to")
    parser.set_defaults(func=_export)


def _export(args: argparse.Namespace) -> int:
    import sys

    from gyrogate.csvio import write_gps_csv, write_imu_csv
    from gyrogate.storage import StorageError
    from gyrogate.storage.recording import database_path, load_recording

    out = Path(args.out)
    path = Path(args.db) if args.db else database_path(args.data_dir)
    skipped: list[str] = []
    try:
        imu, gps = load_recording(path, skipped=skipped)
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    except StorageError as exc:
        # Nothing readable at all (no database header, a truncated first page).
        print(f"gyrogate export: cannot read {path}: {exc}", file=sys.stderr)
        return 1
    out.mkdir(parents=True, exist_ok=True)
    write_imu_csv(out / "imu.csv", imu)
    write_gps_csv(out / "gps.csv", gps)
    span = f"{imu.t_s[-1] - imu.t_s[0]:.1f} s" if len(imu) else "empty"
    print(f"exported {len(imu)} IMU samples ({span}) and {len(gps)} fixes to {out}")
    for what in skipped:
        print(f"skipped (unreadable): {what}", file=sys.stderr)
    return 0
