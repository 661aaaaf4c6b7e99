"""`gyrogate bench realtime`: the daemon on the emulators in real time at 240 and 819.2 Hz,
its own CPU apart from the emulators', beside the bare deadline loop measured at the same
time on the same deadlines."""

from __future__ import annotations

import argparse

from gyrogate.errors import UsageError

TARGETS = {240.0: 3.0, 819.2: 8.0}  # the daemon's own CPU, % of one core
TOLERANCE = 1.2  # of the bare loop's missed fraction and p95 lateness, in the same run


def register(benches: argparse._SubParsersAction) -> None:
    parser = benches.add_parser(
        "realtime",
        help="missed samples, lateness, the daemon's own CPU and storage in real time",
        description="Run the whole daemon on the emulators at 240 Hz and 819.2 Hz in real "
        "time (the ADIS16405 emulator precomputed, so that it costs next to nothing), with the "
        "bare acquisition loop on the same deadlines at the same time; report missed "
        "fraction, lateness p50/p95/p99/max, the longest gap between reads, the CPU % of one "
        "core of the daemon's threads and of the emulators' apart, and storage bytes per "
        "hour. --json: one object on the last line, keyed by rate ('240', '819.2').",
    )
    parser.add_argument("--seconds-240", type=float, default=600.0, help="240 Hz run (s)")
    parser.add_argument("--seconds-819", type=float, default=120.0, help="819.2 Hz run (s)")
    parser.add_argument(
        "--bare-seconds",
        type=float,
        help="how long the bare loop runs, from the start of each run (s; default: all of it)",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object on the last line")
    parser.set_defaults(func=_bench)


def _verdict(r: dict) -> dict:
    cpu_max = TARGETS.get(r["rate_hz"], max(TARGETS.values()))
    return {
        "missed_within_1.2x_bare": r["missed_fraction"] <= TOLERANCE * r["bare_missed_fraction"],
        "p95_within_1.2x_bare": r["lateness_p95_ms"] <= TOLERANCE * r["bare_lateness_p95_ms"],
        "cpu_within_target": r["cpu_pct_daemon"] <= cpu_max,
        "cpu_target_percent": cpu_max,
    }


def _bench(args: argparse.Namespace) -> int:
    import json

    from gyrogate.bench.realtime import run_realtime

    runs = [(240.0, args.seconds_240), (819.2, args.seconds_819)]
    if any(s <= 0 for _, s in runs) or (args.bare_seconds is not None and args.bare_seconds <= 0):
        raise UsageError("--seconds-240, --seconds-819 and --bare-seconds must be positive")
    results = {}
    for rate, seconds in runs:
        r = run_realtime(rate, seconds, args.bare_seconds)
        r["targets"] = _verdict(r)
        results[f"{rate:g}"] = r
        print(
            f"{rate:6.1f} Hz {r['seconds']:.0f} s: missed {100 * r['missed_fraction']:.3f} % "
            f"(bare {100 * r['bare_missed_fraction']:.3f} %), lateness p50/p95/p99/max "
            f"{r['lateness_p50_ms']:.3f}/{r['lateness_p95_ms']:.3f}/{r['lateness_p99_ms']:.2f}/"
            f"{r['lateness_max_ms']:.1f} ms (bare p95 {r['bare_lateness_p95_ms']:.3f}, p99 "
            f"{r['bare_lateness_p99_ms']:.2f}), CPU daemon {r['cpu_pct_daemon']:.2f} % "
            f"emulators {r['cpu_pct_emulator']:.2f} % (bare loop {r['bare_cpu_percent']:.2f} "
            f"%), longest gap {r['longest_gap_ms']:.1f} ms (bare {r['bare_longest_gap_ms']:.1f})"
            f", gaps > 10/50/100 ms {r['gaps_over_10ms']}/{r['gaps_over_50ms']}/"
            f"{r['gaps_over_100ms']} (bare {r['bare_gaps_over_10ms']}/"
            f"{r['bare_gaps_over_50ms']}/{r['bare_gaps_over_100ms']}), storage "
            f"{r['storage_bytes_per_hour'] / 1e6:.1f} MB/h",
            flush=True,
        )
    if args.json:
        print(json.dumps(results, separators=(",", ":")))
    return 0
