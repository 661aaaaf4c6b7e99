"""`gyrogate replay`: run a heading method over recorded (or simulated) CSVs.

The recording's own timestamps set the pace: any sample rate, jitter and gaps are fine (the
estimators take dt from the timestamps and do not integrate across a gap longer than their
`max_dt_s`). Empty mx,my,mz fields mean the magnetometer is lost for those samples.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from gyrogate.daemon.declination import replay_context
from gyrogate.errors import UsageError
from gyrogate.magcal_file import load_mag_calibration

__all__ = ["parse_params", "register", "replay_context"]

# Replay feeds this many blocks to run_method at a time, for the progress bar.
_CHUNK_BLOCKS = 256


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "replay",
        help="run a heading method over imu.csv (+ gps.csv), write heading.csv",
        description="Feed a recording to a heading estimator in 40-frame blocks, as the "
        "daemon does, and write t,heading_deg,pitch_deg,roll_deg,bias_x_dps,bias_y_dps,"
        "bias_z_dps,heading_sigma_deg.",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--imu", help="imu.csv: t,gx,gy,gz,ax,ay,az,mx,my,mz")
    source.add_argument(
        "--data-dir", help="a daemon's recording (raw blocks and fixes) instead of CSVs"
    )
    parser.add_argument("--gps", help="gps.csv: t,lat,lon,speed_mps,cog_deg,valid (optional)")
    parser.add_argument(
        "--method",
        required=True,
        metavar="METHOD",
        help="heading method: raw, static, paper or fused (estimator.api.METHODS)",
    )
    parser.add_argument(
        "--declination",
        metavar="DEG|wmm",
        help="magnetic declination, degrees east positive, or `wmm`: the World Magnetic "
        "Model's at the first valid GPS fix (gps.csv times in UTC Unix seconds). Default: "
        "unknown; the methods then report heading against magnetic north, or learn the "
        "offset where they can",
    )
    parser.add_argument(
        "--mounting",
        metavar="ROLL,PITCH,YAW",
        help="how the IMU sits in the car: ZYX roll, pitch, yaw of the sensor's axes in the "
        "car's FRD axes, degrees (e.g. 180,0,30: upside down, turned 30 deg right). Default: "
        "learned from the drive (fused); given, it is used and checked against what is learned",
    )
    parser.add_argument(
        "--mag-cal",
        metavar="FILE",
        help='magnetometer calibration JSON {"hard_iron_gauss": [3], "soft_iron": [[3x3]]}, '
        "applied as m_cal = S @ (m - h)",
    )
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a method parameter (VALUE as JSON, e.g. loop_gain_z_per_s=0.1 or "
        'tilt={"accel_noise_g_rthz":0.02}); repeatable',
    )
    parser.add_argument(
        "--block-frames", type=int, default=40, help="samples per block fed to the method"
    )
    parser.add_argument("--out", required=True, help="heading.csv to write")
    parser.set_defaults(func=_replay)


def parse_mounting(
    text: str | None, option: str = "--mounting"
) -> tuple[float, float, float] | None:
    """`ROLL,PITCH,YAW` (degrees) given to `option`, or None."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(abs(v) <= 360.0 for v in values):
        raise UsageError(f"{option} {text!r}: three angles ROLL,PITCH,YAW in degrees")
    return (values[0], values[1], values[2])


def parse_params(items: list[str]) -> dict[str, Any]:
    """NAME=VALUE strings into a dict; VALUE is JSON, or a plain string if it is not."""
    params: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise UsageError(f"--param {item!r}: expected NAME=VALUE")
        try:
            params[name.strip()] = json.loads(value)
        except json.JSONDecodeError:
            params[name.strip()] = value
    return params


def _replay(args: argparse.Namespace) -> int:
    import numpy as np

    from gyrogate.csvio import read_gps_csv, read_imu_csv, write_heading_csv
    from gyrogate.estimator.api import make_estimator, run_method
    from gyrogate.estimator.compass import apply_mag_calibration
    from gyrogate.log import get_logger
    from gyrogate.progress import ProgressBar
    from gyrogate.records import GpsSeries, HeadingSeries

    log = get_logger("gyrogate.replay")
    if args.block_frames < 1:
        raise UsageError(f"--block-frames must be >= 1, got {args.block_frames}")
    if args.data_dir:
        from gyrogate.storage.recording import load_recording

        try:
            imu, gps = load_recording(args.data_dir)
        except FileNotFoundError as exc:
            raise UsageError(str(exc)) from None
        if len(imu) == 0:
            raise UsageError(f"--data-dir {args.data_dir}: no samples recorded")
    else:
        imu = read_imu_csv(args.imu)
        if len(imu) == 0:
            raise UsageError(f"{args.imu}: no samples after the header")
        gps = read_gps_csv(args.gps) if args.gps else GpsSeries.empty()
    if args.mag_cal:
        hard, soft = load_mag_calibration(args.mag_cal)
        imu.mag_gauss = apply_mag_calibration(imu.mag_gauss, hard, soft)
    out = Path(args.out)
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: directory {out.parent} does not exist")

    context = replay_context(args.declination, gps)
    mounting = parse_mounting(args.mounting)
    if mounting is not None:
        import dataclasses

        context = dataclasses.replace(context, mounting_rpy_deg=mounting)
    params = parse_params(args.param)
    try:
        est = make_estimator(args.method, context, **params)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"--method {args.method}: {exc}") from None

    dt = np.diff(imu.t_s)
    rate_hz = 1.0 / float(np.median(dt[dt > 0])) if (dt > 0).any() else float("nan")
    mag_lost = int(np.isnan(imu.mag_gauss).any(axis=1).sum())
    bar = ProgressBar(len(imu), label=f"replay {args.method}")
    parts = []
    n, chunk = len(imu), args.block_frames * _CHUNK_BLOCKS
    for start in range(0, n, chunk):
        # Whole blocks per chunk, each chunk with the fixes of its own time span: the
        # same blocks and the same fixes per block as one run_method over everything.
        part = imu.slice(start, start + chunk)
        t_start = part.t_s[0] if start > 0 else float("-inf")
        t_stop = imu.t_s[start + chunk] if start + chunk < n else float("inf")
        gps_part = gps.between(t_start, t_stop)
        parts.append(run_method(est, part, gps_part, block_frames=args.block_frames))
        bar.advance(len(part))
    bar.close()
    heading = HeadingSeries.concatenate(parts)
    write_heading_csv(out, heading)
    status = getattr(est, "mounting_status", None)
    if status is not None:
        m = status()
        fields = {k: round(v, 2) if isinstance(v, float) else v for k, v in m.items()}
        if m.get("disagrees"):
            log.warning("the given mounting disagrees with the learned one", **fields)
        else:
            log.info("mounting", **fields)
    log.info(
        "replay done",
        method=args.method,
        samples=n,
        rate_hz=round(rate_hz, 2),
        duration_s=round(float(imu.t_s[-1] - imu.t_s[0]), 3),
        mag_lost_samples=mag_lost,
        gaps=getattr(est, "gaps", None),
        bad_samples=getattr(est, "bad_samples", None),
        out=str(out),
    )
    return 0
