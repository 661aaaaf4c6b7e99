"""The `gyrogate` command line: one command, a subcommand per job.

Each subcommand lives in `gyrogate.commands.<name>` and exposes `register(subparsers)`, which
adds its parser and sets `func` (a callable taking the parsed args and returning an exit code).
Command modules import their heavy dependencies inside `func`, so `gyrogate --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import types
from collections.abc import Sequence

from gyrogate import __version__
from gyrogate.errors import UsageError

# Order is the order `gyrogate --help` lists them in.
COMMAND_MODULES = [
    "demo",
    "run",
    "status",
    "sim",
    "importer",
    "replay",
    "events",
    "edr",
    "export",
    "report",
    "calibrate",
    "check",
    "config_cmd",
    "fleet",
    "install",
    "bench",
]


def import_optional(module_name: str) -> types.ModuleType | None:
    """The module, or None when that module itself does not exist (a part not installed)."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        return None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gyrogate",
        description="Vehicle telematics gateway: IMU + GPS heading with dynamic gyro bias "
        "compensation, recorded to SQLite and sent to a fleet server.",
    )
    parser.add_argument("--version", action="version", version=f"gyrogate {__version__}")
    parser.add_argument(
        "--log-level", default="info", choices=["debug", "info", "warning", "error"]
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        module = import_optional(f"gyrogate.commands.{name}")
        if module is not None:
            module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from gyrogate.log import configure_logging

    configure_logging(args.log_level)
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # here, not at exit: a closed pipe is handled below
        return code
    except BrokenPipeError:
        # The reader stopped reading (`gyrogate status --json | head -c 10`): not a failure
        # to report. Send what is still buffered nowhere, or Python complains at exit.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 141  # what a writer killed by SIGPIPE gives, as `cat` would
    except UsageError as exc:
        errors = getattr(exc, "errors", None)
        if isinstance(errors, list) and len(errors) > 1:
            # every configuration error on a line of its own, as `config check` lists them
            print(f"gyrogate {args.command}: {len(errors)} errors:", file=sys.stderr)
            for error in errors:
                print(f"  {error}", file=sys.stderr)
        else:
            print(f"gyrogate {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
