"""`gyrogate report`: the paper's Figures 5-7 for any drive or recording, as a PNG."""

from __future__ import annotations

import argparse

DEFAULT_METHODS = "raw,static,paper,fused"


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "report",
        help="plot headings, heading error and gyro bias of a drive to a PNG",
        description="GPS course, compass heading and the gyro heading of each method over time; "
        "the heading error (against truth.csv, or the GPS course above 4 m/s); estimated "
        "against true gyro bias where truth.csv has it.",
    )
    parser.add_argument("--imu", required=True, help="imu.csv (replay format)")
    parser.add_argument("--gps", default=None, help="gps.csv (replay format)")
    parser.add_argument(
        "--truth", default=None, help="truth.csv of a simulated drive (t,heading_deg,...)"
    )
    parser.add_argument(
        "--methods", default=DEFAULT_METHODS, help=f"comma-separated (default {DEFAULT_METHODS})"
    )
    parser.add_argument(
        "--declination",
        type=float,
        default=None,
        help="magnetic declination (deg, east positive); default: not known",
    )
    parser.add_argument(
        "--mag-cal",
        default=None,
        help="magnetometer calibration JSON (as for `gyrogate replay --mag-cal`)",
    )
    parser.add_argument("--title", default=None, help="figure title (default: the imu path)")
    parser.add_argument("--out", required=True, help="output PNG")
    parser.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    import numpy as np

    from gyrogate.app.report import Truth, compute_report, plot_report
    from gyrogate.csvio import read_gps_csv, read_imu_csv, read_table
    from gyrogate.errors import UsageError
    from gyrogate.estimator.api import METHODS
    from gyrogate.records import GpsSeries

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise UsageError(f"unknown method(s) {', '.join(unknown)} (known: {', '.join(METHODS)})")
    imu = read_imu_csv(args.imu)
    if len(imu) < 2:
        raise UsageError(f"{args.imu}: fewer than 2 samples")
    if args.mag_cal:
        from gyrogate.estimator.compass import apply_mag_calibration
        from gyrogate.magcal_file import load_mag_calibration

        hard, soft = load_mag_calibration(args.mag_cal)
        imu.mag_gauss = apply_mag_calibration(imu.mag_gauss, hard, soft)
    gps = read_gps_csv(args.gps) if args.gps else GpsSeries.empty()
    truth = None
    if args.truth:
        cols = read_table(args.truth, ("t", "heading_deg"))
        bias = None
        if all(f"bias_{a}_dps" in cols for a in "xyz"):
            bias = np.column_stack([cols[f"bias_{a}_dps"] for a in "xyz"])
        truth = Truth(cols["t"], cols["heading_deg"], bias)
    data = compute_report(imu, gps, truth, methods, args.declination)
    plot_report(data, args.out, args.title or str(args.imu))
    shown = ", ".join(data.methods) or "none"
    skipped = "".join(f"; {k} {v}" for k, v in data.skipped.items())
    print(f"{args.out}: methods {shown}{skipped}")
    return 0
