"""`gyrogate bench ...`: measurements, with `--json` putting one JSON object on the last line."""

from __future__ import annotations

import argparse

DEFAULT_DRIVES = "clean,exact,paper10,city30,long60,town"
OTHER_BENCHES = ["realtime", "uplink", "ingest", "storage"]


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="benchmarks (accuracy against peers, cost)")
    benches = parser.add_subparsers(dest="bench_command", metavar="BENCHMARK", required=True)
    heading = benches.add_parser(
        "heading",
        help="heading accuracy and cost of our methods and the peers, side by side",
        description="Runs every method of ours (raw, static, paper, fused) and the peers "
        "(VQF, xio Fusion, Madgwick) on the same drives with the same declination. "
        "Simulated drives are scored against truth after the first 10 s; the real town "
        "drive with GPS masked 60 s of every 120 s, inside the masked windows, against GPS "
        "course above 4 m/s after removing each method's median offset. The clean drive "
        "(perfect sensors) comes first: a comparison is only worth trusting if every method "
        "is near perfect there.",
    )
    heading.add_argument("--json", action="store_true", help="one JSON object on the last line")
    heading.add_argument(
        "--drives",
        default=DEFAULT_DRIVES,
        help=f"comma-separated: clean, exact, town, simulator scenarios, or replay directories "
        f"(default {DEFAULT_DRIVES})",
    )
    heading.add_argument("--seed", type=int, default=None, help="seed for the simulated drives")
    heading.add_argument(
        "--methods", default=None, help="comma-separated methods of ours (default: all)"
    )
    heading.add_argument(
        "--peers", default=None, help="comma-separated peers (default: vqf,fusion,madgwick)"
    )
    heading.add_argument(
        "--workdir",
        default=None,
        help="also write the simulated drives' replay CSVs here (default: kept in memory)",
    )
    heading.add_argument(
        "--raw-mag",
        action="store_true",
        help="feed the simulated magnetometer with the car's iron left in (default: calibrated)",
    )
    heading.set_defaults(func=_heading)
    # Other benchmarks live in gyrogate/commands/bench_<name>.py, each with register(benches).
    from gyrogate.cli import import_optional

    for name in OTHER_BENCHES:
        module = import_optional(f"gyrogate.commands.bench_{name}")
        if module is not None:
            module.register(benches)


def _split(text: str | None, known: list[str], what: str) -> list[str]:
    from gyrogate.errors import UsageError

    if text is None:
        return list(known)
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UsageError(f"unknown {what} {', '.join(unknown)} (known: {', '.join(known)})")
    return names


def _heading(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    from gyrogate.bench.compare import drive_json, format_table, run_drive
    from gyrogate.bench.drives import get_drive
    from gyrogate.bench.peers import PEERS
    from gyrogate.errors import UsageError
    from gyrogate.estimator.api import METHODS

    methods = _split(args.methods, list(METHODS), "method(s)")
    peers = _split(args.peers, list(PEERS), "peer(s)")
    drive_names = [d.strip() for d in args.drives.split(",") if d.strip()]
    if not drive_names:
        raise UsageError("--drives is empty")
    # The sanity drive first: nothing after it is worth reading if it fails.
    drive_names.sort(key=lambda n: n not in ("clean", "exact"))

    def progress(label: str) -> None:
        print(f"  running {label} ...", file=sys.stderr, flush=True)

    report: dict[str, object] = {"bench": "heading", "seed": args.seed, "drives": {}}
    unavailable: dict[str, str] = {}
    workdir = Path(args.workdir) if args.workdir else None
    if workdir is not None:
        workdir.mkdir(parents=True, exist_ok=True)
    for name in drive_names:
        progress(f"{name}: loading")
        try:
            drive = get_drive(name, args.seed, workdir, not args.raw_mag)
        except UsageError as exc:
            unavailable[name] = str(exc)
            print(f"== {name}: not available: {exc}\n", flush=True)
            continue
        results = run_drive(drive, methods, peers, progress)
        print(format_table(drive, results) + "\n", flush=True)
        report["drives"][drive.name] = drive_json(drive, results)  # type: ignore[index]
    if unavailable:
        report["unavailable_drives"] = unavailable
    if args.json:
        print(json.dumps(report, separators=(",", ":")))
    return 0
