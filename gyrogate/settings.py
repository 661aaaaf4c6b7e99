"""Typed settings from TOML: defaults in one place, the unit beside every field.

A settings section is a frozen dataclass whose fields are declared with `setting(...)`.
`load_settings` checks a parsed TOML table against the tree of dataclasses and rejects an
unknown key or a bad value with the key path and the reason (all errors at once, every
section checked even when another one failed).

What a field accepts is declared beside it: its type, inclusive bounds (`min`, `max`), a set
of `choices`, and a `check` for a rule of its own (a vehicle id, a database URL, a secret
spec). A float is never NaN (TOML writes `nan`) unless the field says `allow_nan=True`: a NaN
passes every comparison with a bound and would only fail later, deep inside the daemon.

What a field is, is declared beside it too: `secret=True` (the value is a secret spec,
checked at load and resolved where the settings become runtime objects: `secret_paths`,
`resolve_secrets`) and `live=True` (a reload applies it to the running process; any other
change needs a restart: `apply_live`). Each subsystem declares its own section; nothing
lists key paths elsewhere.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

from gyrogate.errors import UsageError
from gyrogate.secrets import check_secret_setting

T = TypeVar("T")


class ConfigError(UsageError):
    """One or more configuration errors, each `key.path: reason`."""

    def __init__(self, errors: list[str]):
        self.errors = errors
        super().__init__("; ".join(errors))


def setting(
    default: Any,
    *,
    unit: str = "",
    doc: str,
    min: float | None = None,
    max: float | None = None,
    choices: Collection[Any] | None = None,
    check: Callable[[str, Any], str | None] | None = None,
    allow_nan: bool = False,
    secret: bool = False,
    live: bool = False,
) -> Any:
    """Declare a settings field with its unit, meaning and what it accepts.

    min, max: inclusive bounds of a number.
    choices: the only values allowed (e.g. the baud rates a UART supports).
    check: `check(key_path, value)` returns the error line (naming the key) or None; it runs
        at load only, so code and tests may still build a section with any value.
    allow_nan: a float may be NaN (refused otherwise).
    secret: the value is a secret spec ("file:/path", "credential:NAME" or ""), never the
        secret itself; refused at load when it is not one (gyrogate.secrets).
    live: a reload of the running process applies a new value (otherwise: restart).
    """
    if secret:
        check = _secret_check(check)
    meta = {
        "unit": unit,
        "doc": doc,
        "min": min,
        "max": max,
        "choices": None if choices is None else tuple(choices),
        "check": check,
        "allow_nan": allow_nan,
        "secret": secret,
        "live": live,
    }
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _secret_check(
    also: Callable[[str, Any], str | None] | None,
) -> Callable[[str, Any], str | None]:
    if also is None:
        return check_secret_setting

    def check(path: str, value: Any) -> str | None:
        return check_secret_setting(path, value) or also(path, value)

    return check


def checked_by(problem: Callable[[Any], str | None]) -> Callable[[str, Any], str | None]:
    """A `check` from a rule that gives the reason a value is bad (or None), e.g.
    `setting(..., check=checked_by(vehicle_id_problem))`."""

    def check(path: str, value: Any) -> str | None:
        reason = problem(value)
        return f"{path}: {reason}" if reason else None

    return check


def section(cls: type[T]) -> T:
    """A nested settings section: its default is the section with all defaults."""
    # The field object stands in for the value, as dataclasses.field() itself does.
    field: T = dataclasses.field(default_factory=cls)
    return field


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin is list:
        return f"a list of {_type_name(get_args(tp)[0])}"
    if tp is type(None):
        return "absent"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _convert(value: Any, tp: Any, path: str, errors: list[str]) -> Any:
    origin = get_origin(tp)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            errors.append(f"{path}: expected a table, got {type(value).__name__}")
            return None
        return _build(tp, value, path, errors)
    if origin in (types.UnionType, typing.Union):
        for option in get_args(tp):
            if option is type(None):
                continue
            trial: list[str] = []
            converted = _convert(value, option, path, trial)
            if not trial:
                return converted
        errors.append(f"{path}: expected {_type_name(tp)}, got {value!r}")
        return None
    if origin is Literal:
        if value not in get_args(tp):
            errors.append(f"{path}: expected {_type_name(tp)}, got {value!r}")
        return value
    if origin is list:
        if not isinstance(value, list):
            errors.append(f"{path}: expected {_type_name(tp)}, got {value!r}")
            return None
        (item_tp,) = get_args(tp)
        return [_convert(v, item_tp, f"{path}[{i}]", errors) for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            errors.append(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            errors.append(f"{path}: expected a number, got {value!r}")
            return None
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            errors.append(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            errors.append(f"{path}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported settings type {tp!r} at {path}")


def _check_value(value: Any, meta: Mapping[str, Any], path: str, errors: list[str]) -> None:
    """The field's own rules (NaN, bounds, choices, check) on a value of the right type."""
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if isinstance(value, int | float) and not isinstance(value, bool):
        if isinstance(value, float) and math.isnan(value) and not meta.get("allow_nan"):
            wanted = f"a number of {meta['unit']}" if meta.get("unit") else "a number"
            errors.append(f"{path}: NaN is not allowed here ({wanted} is expected)")
            return
        lo, hi = meta.get("min"), meta.get("max")
        if lo is not None and value < lo:
            errors.append(f"{path}: {value}{unit} is below the minimum {lo}{unit}")
        if hi is not None and value > hi:
            errors.append(f"{path}: {value}{unit} is above the maximum {hi}{unit}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        allowed = ", ".join(str(c) for c in choices)
        errors.append(f"{path}: {value!r}{unit} is not one of {allowed}")
    check = meta.get("check")
    if check is not None:
        problem = check(path, value)
        if problem:
            errors.append(problem)


def _build(cls: type[T], table: Mapping[str, Any], prefix: str, errors: list[str]) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    errors_before = len(errors)
    for key, value in table.items():
        path = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            known = ", ".join(sorted(fields))
            errors.append(f"{path}: unknown key (known here: {known})")
            continue
        field_errors: list[str] = []
        converted = _convert(value, hints[key], path, field_errors)
        if not field_errors and converted is not None:
            _check_value(converted, fields[key].metadata, path, field_errors)
        errors.extend(field_errors)
        kwargs[key] = converted
    # Only this section's own errors stop it here: its siblings are still built and checked
    # (their cross-field rules too), so one pass reports everything.
    if len(errors) > errors_before:
        return None  # type: ignore[return-value]
    try:
        return cls(**kwargs)
    except ValueError as exc:  # a __post_init__ cross-field check
        errors.append(f"{prefix or '(top level)'}: {exc}")
        return None  # type: ignore[return-value]


def load_settings(cls: type[T], table: Mapping[str, Any]) -> T:
    """Build `cls` from a parsed TOML table, raising ConfigError listing every problem."""
    errors: list[str] = []
    result = _build(cls, table, "", errors)
    if errors:
        raise ConfigError(errors)
    return result


def load_settings_file(cls: type[T], path: str | Path) -> T:
    path = Path(path)
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError([f"{path}: no such file"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{path}: not valid TOML ({exc})"]) from None
    try:
        return load_settings(cls, table)
    except ConfigError as exc:
        raise ConfigError([f"{path}: {e}" for e in exc.errors]) from None


def describe(cls: type, prefix: str = "") -> list[tuple[str, Any, str, str]]:
    """(key path, default, unit, doc) for every leaf setting: the documented defaults."""
    rows: list[tuple[str, Any, str, str]] = []
    hints = typing.get_type_hints(cls)
    instance = cls()
    for f in dataclasses.fields(cls):
        path = f"{prefix}.{f.name}" if prefix else f.name
        if dataclasses.is_dataclass(hints[f.name]):
            rows.extend(describe(hints[f.name], path))
        else:
            rows.append((path, getattr(instance, f.name), f.metadata["unit"], f.metadata["doc"]))
    return rows


def _leaves(obj: Any, prefix: str) -> list[tuple[str, dataclasses.Field[Any], Any]]:
    """(key path, field, value) of every leaf setting of a settings instance."""
    out: list[tuple[str, dataclasses.Field[Any], Any]] = []
    for f in dataclasses.fields(obj):
        path = f"{prefix}.{f.name}" if prefix else f.name
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out.extend(_leaves(value, path))
        else:
            out.append((path, f, value))
    return out


def secret_paths(settings: Any, prefix: str = "") -> list[str]:
    """The key paths of the fields declared `secret=True`, e.g. "uplink.mqtt.password"."""
    return [path for path, f, _ in _leaves(settings, prefix) if f.metadata.get("secret")]


def resolve_secrets(settings: T, resolve: Callable[[str, str], str], prefix: str = "") -> T:
    """A copy of `settings` with every secret field's spec replaced by `resolve(key path,
    spec)` (gyrogate.secrets.resolve_spec reads it); the other fields are the same objects."""
    changes: dict[str, Any] = {}
    for f in dataclasses.fields(settings):  # type: ignore[arg-type]
        path = f"{prefix}.{f.name}" if prefix else f.name
        value = getattr(settings, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            resolved = resolve_secrets(value, resolve, path)
            if resolved is not value:
                changes[f.name] = resolved
        elif f.metadata.get("secret"):
            changes[f.name] = resolve(path, value)
    return dataclasses.replace(settings, **changes) if changes else settings  # type: ignore[type-var]


def apply_live(old: T, new: T, prefix: str = "") -> tuple[T, list[str]]:
    """What a reload does with `new` while running with `old`: the settings to run with (old,
    with every field declared `live=True` taken from new) and the key paths of the other
    fields that changed (they wait for a restart)."""
    changes: dict[str, Any] = {}
    restart: list[str] = []
    for f in dataclasses.fields(old):  # type: ignore[arg-type]
        path = f"{prefix}.{f.name}" if prefix else f.name
        was, now = getattr(old, f.name), getattr(new, f.name)
        if was == now:
            continue
        if dataclasses.is_dataclass(was) and not isinstance(was, type):
            merged, waiting = apply_live(was, now, path)
            restart.extend(waiting)
            if merged != was:
                changes[f.name] = merged
        elif f.metadata.get("live"):
            changes[f.name] = now
        else:
            restart.append(path)
    merged_all = dataclasses.replace(old, **changes) if changes else old  # type: ignore[type-var]
    return merged_all, restart
