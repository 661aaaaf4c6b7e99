"""`gyrogate bench realtime`: the daemon on the emulators in real time at 240 and 819.2 Hz,
with the bare deadline loop (the machine's floor) measured before and after it."""

from __future__ import annotations

import argparse

from gyrogate.errors import UsageError

TARGETS = {240.0: 10.0, 819.2: 25.0}  # CPU % of one core


def register(benches: argparse._SubParsersAction) -> None:
    parser = benches.add_parser(
        "realtime",
        help="missed samples, lateness, CPU and storage of the daemon in real time",
        description="Run the whole daemon on the emulators at 240 Hz and 819.2 Hz in real "
        "time, each between two runs of the bare acquisition loop; report missed fraction, "
        "lateness p50/p95/p99/max, CPU % of one core and storage bytes per hour.",
    )
    parser.add_argument("--seconds-240", type=float, default=600.0, help="240 Hz run (s)")
    parser.add_argument("--seconds-819", type=float, default=120.0, help="819.2 Hz run (s)")
    parser.add_argument(
        "--bare-seconds", type=float, help="each bare-loop run (s; default min(run, 60))"
    )
    parser.add_argument("--json", action="store_true", help="one JSON object on the last line")
    parser.set_defaults(func=_bench)


def _verdict(r: dict) -> dict:
    tol = 1.2
    cpu_max = TARGETS.get(r["rate_hz"], 25.0)
    return {
        "missed_within_1.2x_bare": r["missed_fraction"] <= tol * r["bare_missed_fraction"],
        "p95_within_1.2x_bare": r["lateness_p95_ms"] <= tol * r["bare_lateness_p95_ms"],
        "cpu_within_target": r["cpu_percent"] <= cpu_max,
        "cpu_target_percent": cpu_max,
    }


def _bench(args: argparse.Namespace) -> int:
    import json

    from gyrogate.bench.realtime import run_realtime

    runs = [(240.0, args.seconds_240), (819.2, args.seconds_819)]
    if any(s <= 0 for _, s in runs):
        raise UsageError("--seconds-240 and --seconds-819 must be positive")
    results = []
    for rate, seconds in runs:
        r = run_realtime(rate, seconds, args.bare_seconds)
        r["targets"] = _verdict(r)
        results.append(r)
        print(
            f"{rate:6.1f} Hz {r['seconds']:.0f} s: missed {100 * r['missed_fraction']:.3f} % "
            f"(bare {100 * r['bare_missed_fraction']:.3f} %), lateness p50/p95/p99/max "
            f"{r['lateness_p50_ms']:.3f}/{r['lateness_p95_ms']:.3f}/{r['lateness_p99_ms']:.2f}/"
            f"{r['lateness_max_ms']:.1f} ms (bare p95 {r['bare_lateness_p95_ms']:.3f}, p99 "
            f"{r['bare_lateness_p99_ms']:.2f}), CPU {r['cpu_percent']:.1f} % "
            f"(bare {r['bare_cpu_percent']:.1f} %), longest gap {r['longest_gap_ms']:.1f} ms "
            f"(bare {r['bare_longest_gap_ms']:.1f}), gaps > 10/50/100 ms "
            f"{r['gaps_over_10ms']}/{r['gaps_over_50ms']}/{r['gaps_over_100ms']} (bare "
            f"{r['bare_gaps_over_10ms']}/{r['bare_gaps_over_50ms']}/{r['bare_gaps_over_100ms']}), "
            "storage "
            f"{r['storage_bytes_per_hour'] / 1e6:.1f} MB/h",
            flush=True,
        )
    if args.json:
        first = dict(results[0])
        first["runs"] = results
        print(json.dumps(first, separators=(",", ":")))
    return 0
