"""`gyrogate import vn100 ...`: other systems' recordings into the replay format."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("import", help="convert another system's recording to replay CSVs")
    kinds = parser.add_subparsers(dest="import_kind", metavar="FORMAT", required=True)
    vn = kinds.add_parser(
        "vn100",
        help="a VectorNav VN-100 drive (*_imu.csv + *_gps.csv)",
        description="Write imu.csv and gps.csv (replay format) and vn100.csv (the VN-100's own "
        "yaw/pitch/roll, a peer estimate) into --out. GPS speed and course are derived "
        "from successive GGA positions.",
    )
    vn.add_argument("--imu", required=True, help="the VN-100 *_imu.csv")
    vn.add_argument("--gps", required=True, help="the matching *_gps.csv")
    vn.add_argument("--out", required=True, help="output directory (created if missing)")
    vn.set_defaults(func=_vn100)


def _vn100(args: argparse.Namespace) -> int:
    from gyrogate.importers import import_vn100

    s = import_vn100(args.imu, args.gps, args.out)
    print(
        f"{args.out}: {s.imu_samples} IMU samples at {s.imu_rate_hz:.1f} Hz over "
        f"{s.duration_s:.0f} s, {s.gps_valid}/{s.gps_fixes} GPS fixes valid"
        + (
            f", skipped {s.skipped_imu_rows} IMU and {s.skipped_gps_rows} GPS rows"
            if s.skipped_imu_rows or s.skipped_gps_rows
            else ""
        )
    )
    return 0
