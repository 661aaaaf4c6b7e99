"""`gyrogate bench uplink`: store-and-forward over the emulated GPRS link with an outage."""

from __future__ import annotations

import argparse


def register(benches: argparse._SubParsersAction) -> None:
    p = benches.add_parser(
        "uplink",
        help="records, loss, duplicates, latency and backlog drain over the emulated GPRS link",
        description="A drive at 1 Hz through the LEON-G100 emulator (27 kbit/s up, 500-1000 ms "
        "round trip) to a local broker, with a network outage in the middle; the outage runs "
        "on an accelerated clock (nothing crosses the link then), everything measured runs in "
        "real time. bench/uplink.py documents the figures.",
    )
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")
    p.add_argument("--warm-s", type=float, default=90.0, help="live-only phase (s), default 90")
    p.add_argument("--outage-s", type=float, default=600.0, help="outage (s), default 600")
    p.add_argument(
        "--recovery-s", type=float, default=200.0, help="phase after the outage (s), default 200"
    )
    p.add_argument(
        "--outage-speed", type=float, default=20.0, help="clock speed during the outage (x20)"
    )
    p.add_argument("--seed", type=int, default=1, help="emulator seed (round-trip times)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json
    import sys

    from gyrogate.errors import UsageError

    if min(args.warm_s, args.recovery_s) < 20 or args.outage_s < 0 or args.outage_speed <= 0:
        raise UsageError("--warm-s and --recovery-s need >= 20 s, the outage >= 0, speed > 0")
    from gyrogate.bench.uplink import format_report, run_uplink_bench
    from gyrogate.log import configure_logging

    configure_logging("error")

    def progress(text: str) -> None:
        print(f"  {text} ...", file=sys.stderr, flush=True)

    report = run_uplink_bench(
        warm_s=args.warm_s,
        outage_s=args.outage_s,
        recovery_s=args.recovery_s,
        outage_speed=args.outage_speed,
        seed=args.seed,
        progress=progress,
    )
    print(format_report(report), flush=True)
    if args.json:
        print(json.dumps(report, separators=(",", ":")))
    return 0
