"""`gyrogate bench ingest`: fleet ingest throughput, latency, loss, duplicates and CPU."""

from __future__ import annotations

import argparse


def register(benches: argparse._SubParsersAction) -> None:
    p = benches.add_parser(
        "ingest",
        help="fleet ingest: simulated vehicles -> MQTT -> workers -> PostgreSQL",
        description="N simulated vehicles (1 record/s each, batched per publish) against a "
        "private mosquitto and PostgreSQL, once per worker count: records/s, latency "
        "publish -> returned commit, lost records, records stored twice (must be 0), "
        "duplicates received and absorbed, CPU per 1,000 records by role.",
    )
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")
    p.add_argument("--vehicles", type=int, default=5000, help="simulated vehicles (5000)")
    p.add_argument("--seconds", type=float, default=20.0, help="publishing time, s (20)")
    p.add_argument("--workers", default="1,2", help="worker counts, comma-separated (1,2)")
    p.add_argument("--batch", type=int, default=5, help="records per publish (5)")
    p.add_argument("--publishers", type=int, default=2, help="publisher processes (2)")
    p.add_argument("--db", default=None, help="PostgreSQL URL (a fresh schema per run) or 'sqlite'")
    p.add_argument("--mqtt", default=None, help="broker HOST:PORT (default: private mosquitto)")
    p.add_argument(
        "--worker-setting",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a `fleet worker` setting for every worker, as in its TOML file (repeatable), "
        "e.g. batch_max_records=500",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json

    from gyrogate.bench.ingest import DEFAULT_PG, IngestBenchConfig, format_table, run
    from gyrogate.errors import UsageError

    try:
        workers = tuple(int(w) for w in args.workers.split(",") if w.strip())
    except ValueError:
        raise UsageError(f"--workers {args.workers!r}: comma-separated integers") from None
    if not workers or min(workers) < 1 or args.vehicles < 1 or args.batch < 1:
        raise UsageError("--workers, --vehicles and --batch must be >= 1")
    db = args.db or DEFAULT_PG
    worker_settings = []
    for item in args.worker_setting:
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise UsageError(f"--worker-setting {item!r}: NAME=VALUE")
        worker_settings.append((name.strip(), value.strip()))
    config = IngestBenchConfig(
        vehicles=args.vehicles,
        seconds=args.seconds,
        workers=workers,
        batch_records=args.batch,
        publishers=max(1, args.publishers),
        db_url=db if db != "sqlite" else "sqlite",
        mqtt=args.mqtt,
        worker_settings=tuple(worker_settings),
    )
    report = run(config)
    print(format_table(report))
    if args.json:
        print(json.dumps(report, separators=(",", ":")))
    return 0
