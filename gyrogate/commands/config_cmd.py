"""`gyrogate config check FILE` and `gyrogate config example`."""

from __future__ import annotations

import argparse
import json
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("config", help="check a configuration file, or print an example")
    what = parser.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    check = what.add_parser(
        "check",
        help="validate a configuration file",
        description="Load FILE as the daemon would; print every error with its key path and "
        "reason (exit 2), or the settings that differ from the defaults (exit 0).",
    )
    check.add_argument("file", help="TOML configuration file")
    check.set_defaults(func=_check)
    example = what.add_parser(
        "example", help="print a configuration with every key, its unit, meaning and default"
    )
    example.set_defaults(func=_example)


def _toml_value(value: Any) -> str:
    # JSON's strings, numbers, booleans and arrays are valid TOML for these values.
    return json.dumps(value)


def example_toml() -> str:
    """Every key of GatewaySettings at its default, documented; unset ones commented out."""
    from gyrogate.app.config import GatewaySettings
    from gyrogate.settings import describe

    lines = [
        "# gyrogate configuration: every key with its default. Units are in the comments.",
        "# Check a file with `gyrogate config check FILE`.",
    ]
    current = None
    for path, default, unit, doc in describe(GatewaySettings):
        table, key = path.rsplit(".", 1) if "." in path else ("", path)
        if table != current:
            lines += ["", f"[{table}]"]
            current = table
        lines.append(f"# {doc}" + (f" [{unit}]" if unit else ""))
        lines.append(f"# {key} =" if default is None else f"{key} = {_toml_value(default)}")
    return "\n".join(lines) + "\n"


def _example(args: argparse.Namespace) -> int:
    print(example_toml(), end="")
    return 0


def _check(args: argparse.Namespace) -> int:
    from gyrogate.app.config import GatewaySettings
    from gyrogate.settings import ConfigError, describe, load_settings_file

    try:
        settings = load_settings_file(GatewaySettings, args.file)
    except ConfigError as exc:
        for error in exc.errors:
            print(error)
        print(f"{args.file}: {len(exc.errors)} error(s)")
        return 2
    changed = []
    defaults = {path: default for path, default, *_ in describe(GatewaySettings)}
    for path, default in defaults.items():
        value: Any = settings
        for part in path.split("."):
            value = getattr(value, part)
        if value != default:
            changed.append(f"  {path} = {_toml_value(value)}")
    print(f"{args.file}: ok, {len(changed)} setting(s) differ from the defaults")
    for line in changed:
        print(line)
    return 0
