"""`gyrogate bench mounting`: the online mounting alignment on random 3-D mountings."""

from __future__ import annotations

import argparse


def register(benches: argparse._SubParsersAction) -> None:
    p = benches.add_parser(
        "mounting",
        help="learned IMU mounting against the truth, and the heading against a given mounting",
        description="city30 drives on the scored seeds, each with the IMU in a random 3-D "
        "mounting drawn from the seed (and knocked into another half way); bench/mounting.py "
        "documents the figures.",
    )
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")
    p.add_argument("--out", default=None, help="also write the JSON object to this file")
    p.add_argument(
        "--seeds",
        default=None,
        help="comma-separated seeds (default: the scored seeds 101-105, never used for tuning)",
    )
    p.add_argument("--duration-s", type=float, default=600.0, help="drive length (s)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    from gyrogate.bench.mounting import (
        SCORED_SEEDS,
        TUNING_SEEDS,
        markdown_table,
        run_seed,
        summarize,
    )
    from gyrogate.errors import UsageError

    try:
        seeds = [int(x) for x in args.seeds.split(",")] if args.seeds else list(SCORED_SEEDS)
    except ValueError:
        raise UsageError(f"--seeds: not a list of integers: {args.seeds!r}") from None
    if args.duration_s < 480.0:
        raise UsageError("--duration-s needs >= 480 s (learning, a knock at 300 s, relearning)")
    rows = []
    for seed in seeds:
        print(f"  seed {seed} ...", file=sys.stderr, flush=True)
        rows.append(run_seed(seed, duration_s=args.duration_s))
    report = {
        "bench": "mounting",
        "command": "gyrogate bench mounting " + " ".join(sys.argv[3:]),
        "scored_seeds": seeds,
        "tuning_seeds": list(TUNING_SEEDS),
        "seeds": rows,
        "summary": summarize(rows),
    }
    print(markdown_table(report), end="", flush=True)
    text = json.dumps(report, separators=(",", ":"))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    if args.json:
        print(text)
    return 0
