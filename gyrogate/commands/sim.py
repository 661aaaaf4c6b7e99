"""`gyrogate sim ...`: the simulated world from the command line."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("sim", help="simulated drives and devices")
    simsub = parser.add_subparsers(dest="sim_command", metavar="SUBCOMMAND", required=True)
    drive = simsub.add_parser(
        "drive",
        help="write imu.csv, gps.csv and truth.csv of a simulated drive",
        description="Simulate a drive straight from the models and write the replay CSVs "
        "(imu.csv, gps.csv) and the truth (truth.csv); print a summary with how far raw and "
        "static-compensated gyro integration drift.",
    )
    drive.add_argument(
        "--scenario",
        required=True,
        help="scenario name (paper10, city30, long60, ...) or TOML file",
    )
    drive.add_argument("--out", required=True, help="output directory (created if missing)")
    drive.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    drive.add_argument(
        "--rate-hz", type=float, default=240.0, help="IMU sample rate of imu.csv (Hz, default 240)"
    )
    drive.add_argument(
        "--clean",
        action="store_true",
        help="perfect sensors: no bias, drift, noise, iron, disturbances, dropouts or outages",
    )
    drive.add_argument(
        "--mount-rpy",
        metavar="ROLL,PITCH,YAW",
        default=None,
        help="the IMU's real mounting, overriding the scenario's imu.mount_rpy_deg: ZYX roll, "
        "pitch, yaw of the sensor's axes in the car's, degrees; imu.csv is then in the sensor's",
    )
    drive.set_defaults(func=_drive)
    listing = simsub.add_parser(
        "scenarios", help="list the shipped scenarios (--keys: every scenario setting)"
    )
    listing.add_argument(
        "--keys", action="store_true", help="every key of a scenario file: default, unit, meaning"
    )
    listing.set_defaults(func=_scenarios)


def _scenarios(args: argparse.Namespace) -> int:
    from gyrogate.settings import describe
    from gyrogate.sim.scenario import Scenario, load_scenario, scenario_names

    if args.keys:
        for path, default, unit, doc in describe(Scenario):
            unit_text = f" [{unit}]" if unit else ""
            print(f"{path} = {default!r}{unit_text}: {doc}")
        return 0
    for name in scenario_names():
        sc = load_scenario(name)
        print(f"{name:10s} {sc.duration_s / 60:4.0f} min  {sc.description}")
    return 0


def _drive(args: argparse.Namespace) -> int:
    import sys
    import time
    from pathlib import Path

    from gyrogate.errors import UsageError
    from gyrogate.sim.drive import format_summary, generate_drive, summarize, write_drive
    from gyrogate.sim.world import World

    if not 1.0 <= args.rate_hz <= 819.2:
        raise UsageError(f"--rate-hz {args.rate_hz:g}: must be between 1 and 819.2 Hz")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed {args.seed}: must be >= 0")
    t0 = time.monotonic()
    try:
        Path(args.out).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {args.out}: {exc.strerror or exc}") from None
    world = World.from_scenario(args.scenario, seed=args.seed, clean=args.clean)
    if args.mount_rpy is not None:
        import dataclasses

        from gyrogate.commands.replay import parse_mounting

        rpy = parse_mounting(args.mount_rpy, "--mount-rpy")
        sc = world.scenario
        imu = dataclasses.replace(sc.imu, mount_rpy_deg=list(rpy or (0.0, 0.0, 0.0)))
        world = World(dataclasses.replace(sc, imu=imu))
    samples = int(world.duration_s * args.rate_hz)
    verbose = samples > 200_000
    if verbose:
        print(f"simulating {world.duration_s / 60:.0f} min ({samples} samples)...", file=sys.stderr)
    drive = generate_drive(world, args.rate_hz)
    if verbose:
        print(f"writing CSV files to {args.out} ...", file=sys.stderr)
    try:
        paths = write_drive(drive, args.out)
    except OSError as exc:
        raise UsageError(f"--out {args.out}: {exc.strerror or exc}") from None
    print(format_summary(summarize(drive)))
    print(f"wrote {', '.join(str(p) for p in paths.values())} in {time.monotonic() - t0:.1f} s")
    return 0
