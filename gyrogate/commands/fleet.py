"""`gyrogate fleet serve|worker|add-vehicle|retention`: the fleet server."""

from __future__ import annotations

import argparse


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="TOML file; its [fleet] table is used")
    p.add_argument("--db", default=None, help="database URL or SQLite path (default fleet.db)")
    p.add_argument("--pg-schema", default=None, help="PostgreSQL schema")


def _mqtt(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mqtt", default=None, help="broker HOST:PORT ('' : no MQTT ingest)")
    p.add_argument("--group", default=None, help="shared-subscription group name")
    p.add_argument("--client-id", default=None, help="MQTT client id (prefix for serve)")


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("fleet", help="the fleet server: ingest, query API, live page")
    cmds = parser.add_subparsers(dest="fleet_command", metavar="COMMAND", required=True)

    serve = cmds.add_parser(
        "serve",
        help="HTTP ingest + query API + live page, and N supervised MQTT ingest workers",
    )
    _common(serve)
    _mqtt(serve)
    serve.add_argument("--http", default=None, help="HTTP HOST:PORT ('' : no HTTP server)")
    serve.add_argument("--workers", type=int, default=None, help="MQTT worker processes")
    serve.set_defaults(func=_serve)

    worker = cmds.add_parser("worker", help="one MQTT ingest worker in the foreground")
    _common(worker)
    _mqtt(worker)
    worker.set_defaults(func=_worker)

    drain = cmds.add_parser(
        "drain-session",
        help="store what the broker still holds for worker client ids no longer in use, "
        "then close their sessions (after removing or renaming a worker)",
    )
    _common(drain)
    _mqtt(drain)
    drain.add_argument("client_ids", nargs="+", metavar="CLIENT_ID", help="client id to drain")
    drain.set_defaults(func=_drain_session)

    add = cmds.add_parser("add-vehicle", help="register a vehicle and print its new HTTP token")
    _common(add)
    add.add_argument("vehicle", help="vehicle id (letters, digits, . _ -)")
    add.add_argument(
        "--rotate",
        action="store_true",
        help="the vehicle is registered already: replace its token (the old one stops working)",
    )
    add.set_defaults(func=_add_vehicle)

    ret = cmds.add_parser("retention", help="delete records older than --days now")
    _common(ret)
    ret.add_argument("--days", type=float, default=None, help="age limit (default: settings)")
    ret.set_defaults(func=_retention)


def _settings(args: argparse.Namespace):
    import tomllib
    from pathlib import Path

    from gyrogate.errors import UsageError
    from gyrogate.fleet.service import with_overrides
    from gyrogate.fleet.settings import FleetSettings
    from gyrogate.settings import load_settings

    settings = FleetSettings()
    if args.config:
        try:
            table = tomllib.loads(Path(args.config).read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise UsageError(f"{args.config}: {exc}") from None
        settings = load_settings(FleetSettings, table.get("fleet", {}))
    return with_overrides(
        settings,
        db_url=args.db,
        pg_schema=args.pg_schema,
        mqtt=getattr(args, "mqtt", None),
        group=getattr(args, "group", None),
        client_id=getattr(args, "client_id", None),
        http=getattr(args, "http", None),
        workers=getattr(args, "workers", None),
    )


def _serve(args: argparse.Namespace) -> int:
    from gyrogate.fleet.service import serve

    return serve(_settings(args), args.log_level)


def _worker(args: argparse.Namespace) -> int:
    from gyrogate.errors import UsageError
    from gyrogate.fleet.mqtt_ingest import default_client_id
    from gyrogate.fleet.service import run_worker

    settings = _settings(args)
    if not settings.mqtt:
        raise UsageError("--mqtt is empty")
    return run_worker(settings, default_client_id(settings))


def _drain_session(args: argparse.Namespace) -> int:
    import threading

    from gyrogate.errors import UsageError
    from gyrogate.fleet.service import drain_session, open_db, parse_mqtt_address

    settings = _settings(args)
    if not settings.mqtt:
        raise UsageError("--mqtt is empty")
    parse_mqtt_address(settings.mqtt)
    db = open_db(settings)
    stop = threading.Event()
    try:
        for cid in args.client_ids:
            if not drain_session(settings, db, cid, stop):
                return 1
            print(f"{cid}: drained and closed")
    except KeyboardInterrupt:
        stop.set()
        return 130
    finally:
        db.close()
    return 0


def _add_vehicle(args: argparse.Namespace) -> int:
    from gyrogate.errors import UsageError
    from gyrogate.fleet.service import open_db

    db = open_db(_settings(args))
    try:
        token = db.add_vehicle(args.vehicle, rotate=args.rotate)
    except ValueError as exc:  # a bad id, or VehicleExists without --rotate
        raise UsageError(str(exc)) from None
    finally:
        db.close()
    print(token)
    return 0


def _retention(args: argparse.Namespace) -> int:
    from gyrogate.fleet.service import open_db

    settings = _settings(args)
    days = settings.retention_days if args.days is None else args.days
    db = open_db(settings)
    try:
        print(db.retention(days * 86400.0))
    finally:
        db.close()
    return 0
