"""`gyrogate events`: harsh braking, acceleration, cornering and impacts in a recording."""

from __future__ import annotations

import argparse

from gyrogate.errors import UsageError

EVENT_COLUMNS = (
    "kind",
    "start_s",
    "end_s",
    "peak_g",
    "delta_v_mps",
    "speed_before_mps",
    "speed_after_mps",
    "heading_deg",
    "lat_deg",
    "lon_deg",
    "saturated",
    "gps_checked",
)


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "events",
        help="driving events (harsh braking, acceleration, cornering, impacts) in imu.csv",
        description="Run the driving-event detector over a recording in 1 s blocks, as the "
        "gateway would, and list the events: harsh braking, acceleration and cornering "
        "(smoothed horizontal acceleration beyond a threshold for a minimum time, gravity "
        "taken out) and impacts (a pulse beyond 2.5 g for 10 ms; `saturated` when an axis "
        "reached the sensor's 18 g). With gps.csv, a braking must show a speed drop and an "
        "acceleration a speed gain, and each event gets the speed before and after and the "
        "position. The accelerometer columns must be in the car's frame (x forward, y right, "
        "z down, in g), as `gyrogate export` and `gyrogate sim drive` write them.",
        epilog="The thresholds and their defaults are in docs/events.md; --set changes one, "
        "e.g. --set braking_g=0.4.",
    )
    parser.add_argument("--imu", required=True, help="imu.csv: t,gx,gy,gz,ax,ay,az,mx,my,mz")
    parser.add_argument("--gps", help="gps.csv: t,lat,lon,speed_mps,cog_deg,valid (optional)")
    parser.add_argument(
        "--heading",
        help="heading.csv from `gyrogate replay` (t,heading_deg,...): the heading at each "
        "event (optional)",
    )
    parser.add_argument("--out", help="write the events here as CSV (default: only list them)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="one detector setting (repeatable): braking_g, acceleration_g, cornering_g, "
        "min_duration_s, impact_g, ...",
    )
    parser.set_defaults(func=_events)


def _settings(pairs: list[str]):
    import dataclasses

    from gyrogate.estimator.events import EventSettings
    from gyrogate.settings import load_settings

    table: dict[str, float] = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep:
            raise UsageError(f"--set {pair!r}: expected NAME=VALUE")
        try:
            table[name.strip()] = float(value)
        except ValueError:
            raise UsageError(f"--set {pair!r}: {value!r} is not a number") from None
    known = {f.name for f in dataclasses.fields(EventSettings)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise UsageError(f"--set: unknown setting {unknown[0]} (known: {', '.join(sorted(known))})")
    return load_settings(EventSettings, table)


def _events(args: argparse.Namespace) -> int:
    import numpy as np

    from gyrogate.csvio import read_gps_csv, read_heading_csv, read_imu_csv
    from gyrogate.estimator.events import detect_series

    settings = _settings(args.set)
    imu = read_imu_csv(args.imu)
    if len(imu.t_s) < 2:
        raise UsageError(f"{args.imu}: fewer than 2 samples")
    gps_t = speed = lat = lon = None
    if args.gps:
        gps = read_gps_csv(args.gps)
        ok = gps.valid & np.isfinite(gps.speed_mps)
        gps_t, speed, lat, lon = gps.t_s[ok], gps.speed_mps[ok], gps.lat_deg[ok], gps.lon_deg[ok]
    heading = None
    if args.heading:
        h = read_heading_csv(args.heading)
        known = np.isfinite(h.heading_deg)
        if not known.any():
            raise UsageError(f"{args.heading}: no heading in it")
        # unwrap before interpolating so 359 -> 1 does not pass through 180
        unwrapped = np.degrees(np.unwrap(np.radians(h.heading_deg[known])))
        heading = np.interp(imu.t_s, h.t_s[known], unwrapped) % 360.0
    events, state = detect_series(
        imu.t_s, imu.accel_g, gps_t, speed, lat, lon, heading, settings=settings
    )
    span = imu.t_s[-1] - imu.t_s[0]
    refused = f", {state.rejected} refused by the GPS speed" if state.rejected else ""
    print(f"{len(events)} events in {span:.1f} s{refused}")
    for e in events:
        speeds = ""
        if e.speed_before_mps is not None:
            after = "?" if e.speed_after_mps is None else f"{e.speed_after_mps:.1f}"
            speeds = f"  {e.speed_before_mps:.1f} -> {after} m/s"
        flag = "  SATURATED" if e.saturated else ""
        print(
            f"{e.start_s:10.2f} s  {e.kind:<12} {e.duration_s:5.2f} s  peak {e.peak_g:5.2f} g  "
            f"dv {e.delta_v_mps:6.2f} m/s{speeds}{flag}"
        )
    if args.out:
        _write(args.out, events)
    return 0


def _write(path: str, events) -> None:
    import csv

    def cell(v) -> str:
        if v is None:
            return ""
        if isinstance(v, bool):
            return "1" if v else "0"
        if isinstance(v, float):
            return f"{v:.6f}"
        return str(v)

    try:
        with open(path, "w", encoding="utf-8", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(EVENT_COLUMNS)
            for e in events:
                d = e.to_dict()
                w.writerow([cell(d[c]) for c in EVENT_COLUMNS])
    except OSError as exc:
        raise UsageError(f"{path}: cannot write: {exc.strerror}") from None
