"""`gyrogate bench edr`: what the event data recorder costs per block and per trigger."""

from __future__ import annotations

import argparse


def register(benches: argparse._SubParsersAction) -> None:
    p = benches.add_parser(
        "edr",
        help="event data recorder: cost per block on the event loop, freeze and commit times",
        description="The EDR component over the ADIS16405 emulator's blocks at 240 Hz (cost "
        "per block on the event loop), then frozen windows written to a recorder file (the "
        "pre-trigger window's commit, one post-trigger block's commit). bench/edr.py documents "
        "the figures; fsync is the filesystem's, so give --dir on the one that matters.",
    )
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")
    p.add_argument("--dir", default=None, help="where the recorder file goes (default: tmp)")
    p.add_argument("--blocks", type=int, default=600, help="blocks through the component")
    p.add_argument("--windows", type=int, default=5, help="windows frozen")
    p.add_argument(
        "--uplink",
        action="store_true",
        help="instead: a window's upload beside 1 Hz live records over the emulated GPRS "
        "link, against the records alone (bench/edr_uplink.py; about 9 minutes)",
    )
    p.add_argument("--seconds", type=float, default=240.0, help="--uplink: each drive's length (s)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json

    from gyrogate.bench.edr import format_report, run_edr_bench
    from gyrogate.errors import UsageError
    from gyrogate.log import configure_logging

    if args.blocks < 50 or args.windows < 1:
        raise UsageError("--blocks needs >= 50 (a pre-trigger window), --windows >= 1")
    configure_logging("error")
    if args.uplink:
        from gyrogate.bench.edr_uplink import format_report as uplink_report
        from gyrogate.bench.edr_uplink import run_edr_uplink_bench

        report = run_edr_uplink_bench(drive_s=args.seconds)
        print(uplink_report(report), flush=True)
    else:
        report = run_edr_bench(args.dir, args.blocks, args.windows)
        print(format_report(report), flush=True)
    if args.json:
        print(json.dumps(report, separators=(",", ":")))
    return 0
