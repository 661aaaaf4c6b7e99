"""`gyrogate bench blocks`: the daemon's CPU per 40-frame block, part by part."""

from __future__ import annotations

import argparse


def register(benches: argparse._SubParsersAction) -> None:
    p = benches.add_parser(
        "blocks",
        help="the daemon's CPU per block: decode, health check, estimator, events, storage",
        description="A scenario's drive as the ADIS16405 emulator's 40-frame blocks (the same "
        "blocks every run), through the daemon's per-block code part by part, each timed in "
        "CPU of this process: the least of --reps runs, per block, at each rate. bench/blocks.py "
        "says what each part holds; storage's fsync is the filesystem's (--dir).",
    )
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")
    p.add_argument("--scenario", default="paper10", help="the drive (default paper10)")
    p.add_argument("--seconds", type=float, default=120.0, help="of the drive at each rate (s)")
    p.add_argument(
        "--rates", default="240,819.2", help="comma-separated poll rates, Hz (default 240,819.2)"
    )
    p.add_argument("--reps", type=int, default=5, help="runs; the least is reported")
    p.add_argument("--dir", default=None, help="where the stores go (default: tmp)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json

    from gyrogate.bench.blocks import format_report, run_blocks_bench
    from gyrogate.errors import UsageError
    from gyrogate.log import configure_logging

    try:
        rates = tuple(float(r) for r in args.rates.split(","))
    except ValueError as exc:
        raise UsageError(f"--rates: {exc}") from exc
    if args.seconds <= 0 or args.reps < 1 or not all(r > 0 for r in rates):
        raise UsageError("--seconds and --rates must be positive, --reps at least 1")
    configure_logging("error")
    report = run_blocks_bench(args.scenario, args.seconds, rates, args.reps, args.dir)
    print(format_report(report), flush=True)
    if args.json:
        print(json.dumps(report, separators=(",", ":")))
    return 0
