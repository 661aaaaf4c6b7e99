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
    p.add_argument(
        "--drives",
        default=None,
        help="instead of the 1 Hz outage drive: these simulated drives (comma-separated, "
        "e.g. paper10,city30) through the daemon's pipeline, each under every --configs, "
        "billed bytes per driven hour (bench/uplink.py run_drive_bench)",
    )
    p.add_argument(
        "--configs",
        default=None,
        help="with --drives: comma-separated of 1hz_json, policy_cbor, policy_cbor_age2s, "
        "policy_cbor_age3s, policy_cbor_age8s, "
        "policy_cbor_age30s, policy_cbor_age30s_16k, policy_cbor_age60s_16k, "
        "live_tracking_cbor (default: all; "
        "1hz_json is the baseline; bench/uplink.py DRIVE_CONFIGS)",
    )
    p.add_argument("--seeds", default="own", help="with --drives: seeds, 'own': the scenario's")
    p.add_argument(
        "--speed", type=float, default=10.0, help="with --drives: clock speed of the drive (x10)"
    )
    p.add_argument("--no-tls", action="store_true", help="with --drives: plain MQTT")
    p.add_argument("--out", default=None, help="also write the JSON object to this file")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json
    import sys

    from gyrogate.errors import UsageError

    if min(args.warm_s, args.recovery_s) < 20 or args.outage_s < 0 or args.outage_speed <= 0:
        raise UsageError("--warm-s and --recovery-s need >= 20 s, the outage >= 0, speed > 0")
    from gyrogate.bench.uplink import (
        DRIVE_CONFIGS,
        format_drive_report,
        format_report,
        run_drive_bench,
        run_uplink_bench,
    )
    from gyrogate.log import configure_logging

    configure_logging("error")

    def progress(text: str) -> None:
        print(f"  {text} ...", file=sys.stderr, flush=True)

    if args.drives:
        known = [c[0] for c in DRIVE_CONFIGS]
        configs = tuple(c for c in (args.configs or ",".join(known)).split(",") if c)
        if not configs or set(configs) - set(known) or args.speed <= 0:
            raise UsageError(f"--configs: some of {', '.join(known)}; --speed > 0")
        try:
            seeds = tuple(None if x == "own" else int(x) for x in args.seeds.split(",") if x)
        except ValueError:
            raise UsageError(f"--seeds: integers or 'own', got {args.seeds!r}") from None
        drives = tuple(d for d in args.drives.split(",") if d)
        report = run_drive_bench(
            drives, seeds, configs, args.speed, tls=not args.no_tls, progress=progress
        )
        from gyrogate.commands.bench_onair import emit_report

        return emit_report(report, format_drive_report(report), "uplink", args)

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
