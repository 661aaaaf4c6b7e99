"""`gyrogate check`: probe the car's devices and print what works and what to fix.

The checks and their rows are gyrogate/app/check.py's; this module parses the arguments and
prints the table. Exit 0 when no row FAILs (WARN is not a failure), 1 otherwise. Run it with
the service stopped: the service holds the same ports. `--sim` runs the same probes against
the emulators; `--sim-fault` puts one of them in a fault first (unplugged sensor, silent GPS,
no SIM...).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import replace

from gyrogate.app.check import (
    DEFAULT_CONFIG,
    SIM_FAULTS,
    CheckOptions,
    Row,
    car_openers,
    exit_code,
    load_settings,
    run_checks,
    sim_devices,
)
from gyrogate.errors import UsageError


def format_table(rows: Sequence[Row]) -> str:
    headers = ("device", "check", "status", "value", "what to do")
    cells = [(r.group, r.check, r.status, r.value, r.hint) for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(headers[:4])]
    lines = []
    for row in [headers, *cells]:
        lines.append(
            "  ".join(v.ljust(w) for v, w in zip(row[:4], widths, strict=True)) + "  " + row[4]
        )
    return "\n".join(line.rstrip() for line in lines)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check",
        help="probe the IMU, GPS and modem and print what works and what to fix",
        description="One row per check (OK/WARN/FAIL, value, hint); exit 0 when nothing "
        "fails. Stop the service first: it holds the same devices.",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help=f"configuration TOML (default {DEFAULT_CONFIG} if present, else the defaults)",
    )
    where.add_argument("--sim", action="store_true", help="probe the emulators instead")
    p.add_argument(
        "--sim-fault",
        action="append",
        default=[],
        choices=sorted(SIM_FAULTS),
        help="with --sim: put an emulator in this fault first (repeatable): "
        + "; ".join(f"{k}: {v}" for k, v in SIM_FAULTS.items()),
    )
    p.add_argument(
        "--gps-timeout-s",
        type=float,
        default=None,
        help="wait for NMEA and a fix (s; default 5, 3 with --sim)",
    )
    p.add_argument(
        "--registration-timeout-s",
        type=float,
        default=None,
        help="wait for the network (s; default 30, 3 with --sim)",
    )
    p.set_defaults(func=_run)


def _options(args: argparse.Namespace) -> CheckOptions:
    o = CheckOptions(registration_timeout_s=3.0, gps_timeout_s=3.0) if args.sim else CheckOptions()
    if args.gps_timeout_s is not None:
        o = replace(o, gps_timeout_s=args.gps_timeout_s)
    if args.registration_timeout_s is not None:
        o = replace(o, registration_timeout_s=args.registration_timeout_s)
    return o


def _run(args: argparse.Namespace) -> int:
    if args.sim_fault and not args.sim:
        raise UsageError("--sim-fault needs --sim")
    options = _options(args)
    if args.sim:
        with sim_devices(args.sim_fault) as (settings, openers):
            rows = run_checks(*openers, settings, options)
    else:
        settings = load_settings(args.config)
        rows = run_checks(*car_openers(settings), settings, options)
    print(format_table(rows))
    failed = sum(r.status == "FAIL" for r in rows)
    warned = sum(r.status == "WARN" for r in rows)
    print(f"{len(rows)} checks: {len(rows) - failed - warned} OK, {warned} WARN, {failed} FAIL")
    return exit_code(rows)
