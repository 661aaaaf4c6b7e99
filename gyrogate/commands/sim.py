"""`gyrogate sim ...`: the simulated world from the command line."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("sim", help="simulated drives and devices")
    simsub = parser.add_subparsers(dest="sim_command", metavar="SUBCOMMAND", required=True)
    drive = simsub.add_parser(
        "drive", help="write imu.csv, gps.csv and truth.csv of a simulated drive"
    )
    drive.add_argument("--scenario", required=True, help="scenario name or TOML file")
    drive.add_argument("--out", required=True, help="output directory")
    drive.set_defaults(func=_drive)


def _drive(args: argparse.Namespace) -> int:
    from gyrogate.errors import UsageError

    raise UsageError("sim drive is not available yet")
