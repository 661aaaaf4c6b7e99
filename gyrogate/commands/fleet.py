"""`gyrogate fleet serve|worker|add-vehicle|add-worker|broker-config|...`: the fleet server."""

from __future__ import annotations

import argparse


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        default=None,
        help="the fleet server's configuration file (gyrogate fleet config example)",
    )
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
    serve.add_argument("--tls-cert", default=None, help="serve HTTPS: certificate chain (PEM)")
    serve.add_argument("--tls-key", default=None, help="private key (PEM) of --tls-cert")
    serve.set_defaults(func=_serve)

    worker = cmds.add_parser("worker", help="one MQTT ingest worker in the foreground")
    _common(worker)
    _mqtt(worker)
    # Instrumentation of `gyrogate bench ingest`, not a setting of a deployment.
    worker.add_argument(
        "--commit-log",
        default=None,
        metavar="FILE",
        help="append a line per committed batch: its ingested_at (integer microseconds "
        "since the epoch) and the Unix time its commit returned (what the ingest bench "
        "measures latency to)",
    )
    worker.set_defaults(func=_worker)

    config = cmds.add_parser("config", help="the fleet server's configuration file")
    config_cmds = config.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    example = config_cmds.add_parser(
        "example", help="print a configuration with every key, its unit, meaning and default"
    )
    example.set_defaults(func=_config_example)
    check = config_cmds.add_parser(
        "check", help="validate a configuration file: every error with its key (exit 2)"
    )
    check.add_argument("file", help="the fleet server's TOML configuration file")
    check.set_defaults(func=_config_check)

    drain = cmds.add_parser(
        "drain-session",
        help="store what the broker still holds for worker client ids no longer in use, "
        "then close their sessions (after removing or renaming a worker)",
    )
    _common(drain)
    _mqtt(drain)
    drain.add_argument("client_ids", nargs="+", metavar="CLIENT_ID", help="client id to drain")
    drain.set_defaults(func=_drain_session)

    add = cmds.add_parser(
        "add-vehicle",
        help="register a vehicle and print its new token (HTTP bearer token and broker "
        "password of the broker account named by the vehicle id)",
    )
    _common(add)
    add.add_argument("vehicle", help="vehicle id (letters, digits, . _ -)")
    add.add_argument(
        "--rotate",
        action="store_true",
        help="the vehicle is registered already: replace its token (the old one stops working)",
    )
    _groups(add, "the vehicle")
    add.set_defaults(func=_add_vehicle)

    worker_acct = cmds.add_parser(
        "add-worker",
        help="create a broker account for ingest workers (reads every vehicle's topics) and "
        "print its password",
    )
    _common(worker_acct)
    worker_acct.add_argument("name", help="broker user name (letters, digits, . _ -)")
    worker_acct.add_argument("--rotate", action="store_true", help="replace its password")
    worker_acct.add_argument(
        "--secret-file",
        default=None,
        help="write the password to this file (mode 0600) instead of printing it; use it as "
        "fleet.mqtt_password = 'file:PATH'",
    )
    worker_acct.set_defaults(func=_add_worker)

    op = cmds.add_parser(
        "add-operator",
        help="create an operator account for the query API and the live page; the password "
        "is read from stdin (first line) or asked for on a terminal",
    )
    _common(op)
    op.add_argument("name", help="operator name (letters, digits, . _ -)")
    op.add_argument("--role", choices=["read-only", "admin"], default="read-only")
    op.add_argument(
        "--rotate", action="store_true", help="replace the password and role of an operator"
    )
    _groups(op, "the operator (who sees the vehicles of his groups; an admin sees all)")
    op.set_defaults(func=_add_operator)

    grp = cmds.add_parser(
        "group",
        help="groups of operators and vehicles: an operator sees the vehicles of his groups",
    )
    grp_cmds = grp.add_subparsers(dest="group_command", metavar="ACTION", required=True)
    for action, what in (("add", "put into"), ("remove", "take out of")):
        g = grp_cmds.add_parser(action, help=f"{what} a group operators and vehicles")
        _common(g)
        g.add_argument("group", help="group name (letters, digits, . _ -)")
        g.add_argument("--operator", action="append", default=[], metavar="NAME")
        g.add_argument("--vehicle", action="append", default=[], metavar="ID")
        g.set_defaults(func=_group_change, action=action)
    g = grp_cmds.add_parser("list", help="every group with its operators and vehicles")
    _common(g)
    g.set_defaults(func=_group_list)

    op_token = cmds.add_parser(
        "add-operator-token", help="print a new API bearer token of an operator (shown once)"
    )
    _common(op_token)
    op_token.add_argument("name", help="operator name")
    op_token.set_defaults(func=_add_operator_token)

    bconf = cmds.add_parser(
        "broker-config",
        help="write mosquitto's configuration snippet, password file and ACL file from the "
        "database (then reload the broker: SIGHUP)",
    )
    _common(bconf)
    bconf.add_argument("--out", required=True, help="directory for gyrogate.conf, passwd, acl")
    bconf.add_argument(
        "--listen",
        default="127.0.0.1:1883",
        help="plain MQTT listener HOST:PORT (default 127.0.0.1:1883; '' : none)",
    )
    bconf.add_argument(
        "--tls-listen", default=":8883", help="TLS listener HOST:PORT (with --tls-cert)"
    )
    bconf.add_argument("--tls-cert", default="", help="certificate chain file of the broker")
    bconf.add_argument("--tls-key", default="", help="private key file of the broker")
    bconf.set_defaults(func=_broker_config)

    ret = cmds.add_parser(
        "retention",
        help="delete records older than --days and EDR windows older than --edr-days now",
    )
    _common(ret)
    ret.add_argument(
        "--days", type=float, default=None, help="records' age limit (default: settings)"
    )
    ret.add_argument(
        "--edr-days",
        type=float,
        default=None,
        help="EDR windows' age limit, by trigger time (default: [fleet] edr_retention_days)",
    )
    ret.set_defaults(func=_retention)


def _load(path: str):
    import sys

    from gyrogate.fleet.settings import load_fleet_config

    settings, warning = load_fleet_config(path)
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    return settings


def _config_example(_args: argparse.Namespace) -> int:
    from gyrogate.fleet.settings import example_fleet_toml

    print(example_fleet_toml(), end="")
    return 0


def _config_check(args: argparse.Namespace) -> int:
    from gyrogate.fleet.settings import FleetSettings
    from gyrogate.settings import ConfigError, describe

    try:
        settings = _load(args.file)
    except ConfigError as exc:
        for error in exc.errors:
            print(error)
        print(f"{args.file}: {len(exc.errors)} error(s)")
        return 2
    for key, default, _unit, _doc in describe(FleetSettings):
        value = getattr(settings, key)
        if value != default:
            print(f"{key} = {value!r}" if "password" not in key else f"{key} = (set)")
    print(f"{args.file}: ok")
    return 0


def _groups(p: argparse.ArgumentParser, who: str) -> None:
    p.add_argument(
        "--group",
        action="append",
        default=[],
        metavar="G",
        help=f"put {who} into group G (repeatable; see `fleet group`)",
    )


def _group_change(args: argparse.Namespace) -> int:
    from gyrogate.errors import UsageError
    from gyrogate.fleet.groups import add_members, remove_members
    from gyrogate.fleet.service import open_db

    if not args.operator and not args.vehicle:
        raise UsageError("name at least one --operator or --vehicle")
    change = add_members if args.action == "add" else remove_members
    db = open_db(_settings(args))
    try:
        change(db, args.group, operators_=args.operator, vehicles_=args.vehicle)
    except ValueError as exc:  # a bad group name, an unknown operator or vehicle
        raise UsageError(str(exc)) from None
    finally:
        db.close()
    return 0


def _group_list(args: argparse.Namespace) -> int:
    from gyrogate.fleet.groups import list_groups
    from gyrogate.fleet.service import open_db

    db = open_db(_settings(args))
    try:
        groups = list_groups(db)
    finally:
        db.close()
    for name, members in groups.items():
        print(f"{name}: operators {' '.join(members['operators']) or '-'}; "
              f"vehicles {' '.join(members['vehicles']) or '-'}")  # fmt: skip
    return 0


def _settings(args: argparse.Namespace):
    from gyrogate.fleet.service import with_overrides
    from gyrogate.fleet.settings import FleetSettings

    settings = _load(args.config) if args.config else FleetSettings()
    return with_overrides(
        settings,
        db_url=args.db,
        pg_schema=args.pg_schema,
        mqtt=getattr(args, "mqtt", None),
        group=getattr(args, "group", None),
        client_id=getattr(args, "client_id", None),
        http=getattr(args, "http", None),
        workers=getattr(args, "workers", None),
        http_tls_cert=getattr(args, "tls_cert", None) if args.fleet_command == "serve" else None,
        http_tls_key=getattr(args, "tls_key", None) if args.fleet_command == "serve" else None,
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
    return run_worker(settings, default_client_id(settings), commit_log=args.commit_log)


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
    from gyrogate.fleet.broker_auth import add_vehicle
    from gyrogate.fleet.groups import add_members, check_group_name
    from gyrogate.fleet.service import open_db

    db = open_db(_settings(args))
    try:
        for group in args.group:
            check_group_name(group)
        token = add_vehicle(db, args.vehicle, rotate=args.rotate)
        for group in args.group:
            add_members(db, group, vehicles_=[args.vehicle])
    except ValueError as exc:  # a bad id or group, or VehicleExists without --rotate
        raise UsageError(str(exc)) from None
    finally:
        db.close()
    print(token)
    return 0


def _add_worker(args: argparse.Namespace) -> int:
    from gyrogate.errors import UsageError
    from gyrogate.fleet.broker_auth import add_worker
    from gyrogate.fleet.service import open_db

    db = open_db(_settings(args))
    try:
        password = add_worker(db, args.name, rotate=args.rotate)
    except ValueError as exc:  # a bad name, or AccountExists
        raise UsageError(str(exc)) from None
    finally:
        db.close()
    if args.secret_file:
        write_secret_file(args.secret_file, password)
        print(f"password of {args.name} written to {args.secret_file}")
    else:
        print(password)
    return 0


def _read_password() -> str:
    import getpass
    import sys

    from gyrogate.errors import UsageError

    if not sys.stdin.isatty():
        return sys.stdin.readline().rstrip("\r\n")
    password = getpass.getpass("password: ")
    if getpass.getpass("again: ") != password:
        raise UsageError("the passwords differ")
    return password


def _add_operator(args: argparse.Namespace) -> int:
    from gyrogate.errors import UsageError
    from gyrogate.fleet.groups import add_members, check_group_name
    from gyrogate.fleet.operators import add_operator
    from gyrogate.fleet.service import open_db

    password = _read_password()
    db = open_db(_settings(args))
    try:
        for group in args.group:
            check_group_name(group)
        add_operator(db, args.name, password, args.role, rotate=args.rotate)
        for group in args.group:
            add_members(db, group, operators_=[args.name])
    except ValueError as exc:  # a bad name, group or role, a short password, OperatorExists
        raise UsageError(str(exc)) from None
    finally:
        db.close()
    groups = f", groups {' '.join(args.group)}" if args.group else ""
    print(f"operator {args.name} ({args.role}{groups})")
    return 0


def _add_operator_token(args: argparse.Namespace) -> int:
    from gyrogate.errors import UsageError
    from gyrogate.fleet.operators import add_token
    from gyrogate.fleet.service import open_db

    db = open_db(_settings(args))
    try:
        token = add_token(db, args.name)
    except ValueError as exc:  # UnknownOperator
        raise UsageError(str(exc)) from None
    finally:
        db.close()
    print(token)
    return 0


def write_secret_file(path: str, secret: str) -> None:
    """A new file of mode 0600 holding `secret` (an existing one is replaced)."""
    from pathlib import Path

    from gyrogate.fleet.broker_auth import write_private

    write_private(Path(path), secret, 0o600)


def _broker_config(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gyrogate.errors import UsageError
    from gyrogate.fleet.broker_auth import Listener, write_broker_config
    from gyrogate.fleet.mqtt_ingest import parse_hostport
    from gyrogate.fleet.service import open_db

    if bool(args.tls_cert) != bool(args.tls_key):
        raise UsageError("--tls-cert and --tls-key go together")
    listeners = []
    try:
        if args.listen:
            listeners.append(Listener(*parse_hostport(args.listen, 1883)))
        if args.tls_cert:
            host, port = parse_hostport(args.tls_listen, 8883)
            cert, key = str(Path(args.tls_cert).resolve()), str(Path(args.tls_key).resolve())
            listeners.append(Listener(host, port, cert, key))
    except ValueError:
        raise UsageError("a listener is HOST:PORT") from None
    settings = _settings(args)
    db = open_db(settings)
    try:
        paths = write_broker_config(db, Path(args.out), settings.topic_prefix, listeners)
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from None
    finally:
        db.close()
    for p in paths:
        print(p)
    print("include the directory from mosquitto.conf (include_dir), then reload: SIGHUP")
    return 0


def _retention(args: argparse.Namespace) -> int:
    from gyrogate.fleet.service import open_db, retention_pass

    settings = _settings(args)
    days = settings.retention_days if args.days is None else args.days
    edr_days = settings.edr_retention_days if args.edr_days is None else args.edr_days
    db = open_db(settings)
    try:
        deleted = retention_pass(db, days, edr_days)
        print(" ".join(f"{k}={v}" for k, v in deleted.items()))
    finally:
        db.close()
    return 0
