"""`gyrogate calibrate mag`: fit the magnetometer's hard and soft iron from a recording."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("calibrate", help="sensor calibration")
    what = parser.add_subparsers(dest="calibrate_command", metavar="SENSOR", required=True)
    mag = what.add_parser(
        "mag",
        help="hard/soft-iron fit of the magnetometer",
        description="Fit m_cal = S (m - h) to the magnetometer samples of imu.csv. With "
        "--method auto (default) a 3-D ellipsoid is fitted when the samples cover enough "
        "attitudes, else a horizontal 2-D fit (a car driving circles). The fit is refused, "
        "with the reason, when the data cannot support it. The JSON written is what "
        "`gyrogate replay --mag-cal` and the daemon's [estimator] mag_cal_file read.",
    )
    mag.add_argument("--imu", required=True, help="imu.csv with mx,my,mz (gauss)")
    mag.add_argument("--out", required=True, help="calibration JSON to write")
    mag.add_argument(
        "--method", choices=["auto", "ellipsoid", "horizontal"], default="auto", help="fit"
    )
    mag.set_defaults(func=_mag)


def _mag(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from gyrogate.csvio import read_imu_csv
    from gyrogate.errors import UsageError
    from gyrogate.estimator.magcal import CalibrationRefused, calibrate

    imu = read_imu_csv(args.imu)
    try:
        cal = calibrate(imu.mag_gauss, args.method)
    except CalibrationRefused as exc:
        raise UsageError(f"no calibration written: {exc}") from None
    out = Path(args.out)
    out.write_text(json.dumps(cal.to_json(), indent=2) + "\n", encoding="utf-8")
    h = ", ".join(f"{v:+.4f}" for v in cal.hard_iron_gauss)
    print(f"{cal.method} fit of {cal.samples} samples: hard iron [{h}] gauss")
    print("soft iron:")
    for row in cal.soft_iron:
        print("  " + " ".join(f"{v:+.4f}" for v in row))
    print(
        f"quality: residual {cal.residual_percent:.2f} % of {cal.radius_gauss:.4f} gauss, "
        f"{cal.sectors_covered * 30} deg of heading covered, spread ratio {cal.spread_ratio:.2f}"
    )
    for note in cal.notes:
        print(f"note: {note}")
    print(f"wrote {out}")
    return 0
