"""`gyrogate bench ...`: measurements, with `--json` putting one JSON object on the last line."""

from __future__ import annotations

import argparse

DEFAULT_DRIVES = "clean,exact,paper10,city30,long60,town"
OTHER_BENCHES = ["realtime", "blocks", "uplink", "ingest", "storage", "onair", "mounting", "edr"]


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="benchmarks (accuracy against peers, cost)")
    benches = parser.add_subparsers(dest="bench_command", metavar="BENCHMARK", required=True)
    heading = benches.add_parser(
        "heading",
        help="heading accuracy and cost of our methods and the peers, side by side",
        description="Runs every method of ours (raw, static, paper, fused) and the peers "
        "(VQF, xio Fusion, Madgwick, and the GPS-aided pyins EKF) on the same drives with the "
        "same declination. Every simulated drive runs on each scored seed under two "
        "protocols: GPS fed throughout (scored over the whole drive), and GPS masked 60 s of "
        "every 120 s (scored inside the masked windows only), against truth, every method "
        "from 10 s after the first GPS fix above 5 m/s. The real town drive runs masked only, "
        "against GPS course above 4 m/s after removing each method's median offset. The clean "
        "drive (perfect sensors) comes first: a comparison is only worth trusting if every "
        "method is near perfect there.",
    )
    heading.add_argument("--json", action="store_true", help="one JSON object on the last line")
    heading.add_argument("--out", default=None, help="also write the JSON object to this file")
    heading.add_argument(
        "--drives",
        default=DEFAULT_DRIVES,
        help=f"comma-separated: clean, exact, town, simulator scenarios, or replay directories "
        f"(default {DEFAULT_DRIVES})",
    )
    heading.add_argument(
        "--seeds",
        default=None,
        help="comma-separated seeds for the simulated drives (default: the scored seeds "
        "101-105, never used for tuning)",
    )
    heading.add_argument("--seed", type=int, default=None, help="one seed (as --seeds N)")
    heading.add_argument(
        "--quick", action="store_true", help="the first scored seed only (a small run)"
    )
    heading.add_argument(
        "--protocols", default="fed,masked", help="comma-separated: fed, masked (default both)"
    )
    heading.add_argument(
        "--tables",
        default=None,
        metavar="FILE",
        help="print the README's markdown tables from a saved --out report and run nothing",
    )
    heading.add_argument(
        "--skip",
        default="",
        help="comma-separated PEER@DRIVE pairs not to run (listed under skip in the JSON), e.g. "
        "pyins@long60 where its cost is too high for the run at hand",
    )
    heading.add_argument(
        "--jobs", type=int, default=1, help="drives run in this many processes (default 1)"
    )
    heading.add_argument(
        "--methods", default=None, help="comma-separated methods of ours (default: all)"
    )
    heading.add_argument(
        "--peers", default=None, help="comma-separated peers (default: vqf,fusion,madgwick,pyins)"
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


def _seeds(args: argparse.Namespace) -> list[int]:
    from gyrogate.bench.drives import SCORED_SEEDS
    from gyrogate.errors import UsageError

    if args.seeds:
        try:
            return [int(x) for x in args.seeds.split(",") if x.strip()]
        except ValueError:
            raise UsageError(f"--seeds: not a list of integers: {args.seeds!r}") from None
    if args.seed is not None:
        return [args.seed]
    return list(SCORED_SEEDS[:1] if args.quick else SCORED_SEEDS)


def _heading(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    from gyrogate.bench.compare import run_tasks, summarize, tasks_for
    from gyrogate.bench.drives import PROTOCOLS, TUNING_SEEDS
    from gyrogate.bench.peers import PEERS
    from gyrogate.errors import UsageError
    from gyrogate.estimator.api import METHODS

    if args.tables:
        from gyrogate.bench.compare import markdown_tables

        print(markdown_tables(json.loads(Path(args.tables).read_text())), end="")
        return 0
    methods = _split(args.methods, list(METHODS), "method(s)")
    peers = _split(args.peers, list(PEERS), "peer(s)")
    protocols = _split(args.protocols, list(PROTOCOLS), "protocol(s)")
    drive_names = [d.strip() for d in args.drives.split(",") if d.strip()]
    if not drive_names:
        raise UsageError("--drives is empty")
    seeds = _seeds(args)
    # The sanity drive first: nothing after it is worth reading if it fails.
    drive_names.sort(key=lambda n: n not in ("clean", "exact"))
    workdir = Path(args.workdir) if args.workdir else None
    if workdir is not None:
        workdir.mkdir(parents=True, exist_ok=True)

    def progress(label: str) -> None:
        print(f"  running {label} ...", file=sys.stderr, flush=True)

    report: dict[str, object] = {
        "bench": "heading",
        "command": "gyrogate bench heading " + " ".join(sys.argv[3:]),
        "seeds": seeds,
        "tuning_seeds": list(TUNING_SEEDS),
        "protocols": protocols,
    }
    skip = [p.strip() for p in args.skip.split(",") if p.strip()]
    if any("@" not in p for p in skip):
        raise UsageError(f"--skip wants PEER@DRIVE pairs: {args.skip!r}")
    report["skip"] = skip
    tasks = tasks_for(
        drive_names, seeds, protocols, methods, peers, not args.raw_mag, workdir, skip
    )

    def save(drives: dict, unavailable: dict, complete: bool = False) -> None:
        report["drives"] = drives
        report["summary"] = summarize(drives)
        report["complete"] = complete
        if unavailable:
            report["unavailable_drives"] = unavailable
        if args.out:
            # Written after every drive, so a long run that is cut short keeps what it measured
            # ("complete": false until the end).
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(report, indent=1) + "\n")

    drives, unavailable = run_tasks(tasks, args.jobs, progress, print, save)
    save(drives, unavailable, complete=True)
    text = json.dumps(report, separators=(",", ":"))
    if args.json:
        print(text)
    return 0
