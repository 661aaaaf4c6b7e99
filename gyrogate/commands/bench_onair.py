"""`gyrogate bench onair`: records and payload per driven hour under the record policy, and
the heading and track the fleet rebuilds from them."""

from __future__ import annotations

import argparse


def register(benches: argparse._SubParsersAction) -> None:
    p = benches.add_parser(
        "onair",
        help="records and payload per driven hour (1 Hz JSON vs policy + CBOR), rebuilt heading "
        "and track",
        description="Simulated drives through the daemon's pipeline (the fused estimator, 1 Hz "
        "candidate records) and record policy ([records]), then the CBOR batch; the "
        "heading and the track rebuilt from the decoded batches are scored against the truth "
        "over driving time. bench/onair.py documents the figures.",
    )
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")
    p.add_argument("--out", default=None, help="also write the JSON object to this file")
    p.add_argument("--drives", default="paper10,city30", help="comma-separated scenarios")
    p.add_argument(
        "--seeds",
        default=None,
        help="comma-separated seeds, 'own' for the scenario's own (the tuning seed); default: "
        "own,101,102,103",
    )
    p.add_argument(
        "--records-per-message", type=int, default=None, help="records per CBOR batch (10)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a [records] setting for this run, e.g. --set min_angle_deg=5 (repeatable)",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import sys
    import tomllib

    from gyrogate.bench.onair import (
        RECORDS_PER_MESSAGE,
        SCORED_SEEDS,
        format_report,
        run_onair_bench,
    )
    from gyrogate.daemon.record_policy import RecordPolicySettings
    from gyrogate.errors import UsageError
    from gyrogate.settings import load_settings

    try:
        table = tomllib.loads("\n".join(args.set))
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"--set wants KEY=VALUE in TOML: {exc}") from None
    settings = load_settings(RecordPolicySettings, table)
    if args.seeds:
        try:
            seeds = tuple(
                None if x.strip() == "own" else int(x) for x in args.seeds.split(",") if x.strip()
            )
        except ValueError:
            raise UsageError(f"--seeds: not a list of integers: {args.seeds!r}") from None
    else:
        seeds = (None, *SCORED_SEEDS)
    drives = tuple(d.strip() for d in args.drives.split(",") if d.strip())
    per_message = args.records_per_message or RECORDS_PER_MESSAGE
    if not 1 <= per_message <= 1000:
        raise UsageError("--records-per-message: 1..1000")

    def progress(text: str) -> None:
        print(f"  running {text} ...", file=sys.stderr, flush=True)

    report = run_onair_bench(drives, seeds, settings, per_message, progress)
    return emit_report(report, format_report(report), "onair", args)


def emit_report(report: dict, text: str, bench: str, args: argparse.Namespace) -> int:
    """The table on stdout, the JSON in --out and (--json) as the last line; exit 0."""
    import json
    import sys
    from pathlib import Path

    report["command"] = f"gyrogate bench {bench} " + " ".join(sys.argv[3:])
    print(text, flush=True)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    if args.json:
        print(json.dumps(report, separators=(",", ":")))
    return 0
