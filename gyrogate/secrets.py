"""Secrets (broker password, HTTP token) from a protected file or a systemd credential.

A secret setting holds a *spec*, never the secret itself:
- ``file:/etc/gyrogate/secrets/mqtt-password``: a file readable by its owner only (mode 0600
  or 0400; a group- or world-readable file is refused, the error says how to fix it);
- ``credential:mqtt-password``: ``$CREDENTIALS_DIRECTORY/mqtt-password``, which systemd fills
  from ``LoadCredential=mqtt-password:/path`` in the unit (a private, read-only mount);
- an empty spec: no secret (returns "").

The value is stripped of one trailing newline (``echo`` writes one). `Secret` hides the value
from ``repr``/``str`` so that it does not end up in a log line or a status dump by accident, and
`redact_secrets` is a structlog processor that masks the known secret keys of every event.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable, Mapping, MutableMapping
from pathlib import Path
from typing import Any

from gyrogate.errors import UsageError

REDACTED = "***"
# Keys whose values are secrets wherever they appear (log events, status dictionaries).
SECRET_KEYS = frozenset(
    {"password", "passwd", "token", "secret", "http_token", "mqtt_password", "api_key"}
)
MAX_SECRET_BYTES = 64 * 1024


class SecretError(UsageError):
    """A secret could not be read, or its file is not protected; the message says why."""


class Secret:
    """A secret value that does not print itself. `reveal()` gives it to the one caller that
    needs it (the MQTT login, the HTTP header)."""

    __slots__ = ("_source", "_value")

    def __init__(self, value: str, source: str = "") -> None:
        self._value = value
        self._source = source

    def reveal(self) -> str:
        return self._value

    def __bool__(self) -> bool:
        return bool(self._value)

    def __repr__(self) -> str:
        return f"Secret({self._source or 'inline'!s}, {REDACTED})"

    __str__ = __repr__


def check_permissions(path: Path) -> None:
    """Refuse a secret file that anyone but its owner may read or write."""
    st = path.stat()
    if not stat.S_ISREG(st.st_mode):
        raise SecretError(f"secret {path}: not a regular file")
    loose = st.st_mode & (stat.S_IRWXG | stat.S_IRWXO)
    if loose:
        raise SecretError(
            f"secret {path}: mode {stat.S_IMODE(st.st_mode):04o} lets "
            f"{'the group' if loose & stat.S_IRWXG else 'everyone'} read or write it; "
            f"fix with `chmod 600 {path}` (owned by the service user), or load it as a systemd "
            "credential (LoadCredential=)"
        )


def _read(path: Path, spec: str) -> str:
    try:
        with path.open("rb") as f:
            data = f.read(MAX_SECRET_BYTES + 1)
    except OSError as exc:
        raise SecretError(f"secret {spec!r}: cannot read {path}: {exc.strerror}") from None
    if len(data) > MAX_SECRET_BYTES:
        raise SecretError(f"secret {spec!r}: {path} is larger than {MAX_SECRET_BYTES} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise SecretError(f"secret {spec!r}: {path} is not UTF-8 text") from None
    return text[:-1] if text.endswith("\n") else text


def read_secret(spec: str, *, environ: Mapping[str, str] | None = None) -> Secret:
    """The secret named by `spec` ("file:/path", "credential:name" or ""), see the module doc.

    environ: where $CREDENTIALS_DIRECTORY is looked up (default os.environ).
    Raises SecretError (a UsageError: one line, exit 2) naming the spec and the reason; the
    message never contains the secret. The value read is registered with `redact_secrets`,
    so that no later log line carries it."""
    spec = spec.strip()
    if not spec:
        return Secret("", "none")
    kind, sep, rest = spec.partition(":")
    if not sep or not rest:
        raise SecretError(
            f"secret spec {spec[:5]!r}...: expected 'file:/path' or 'credential:name' "
            "(the value itself never goes in the configuration)"
        )
    if kind == "file":
        path = Path(rest)
        if not path.is_absolute():
            raise SecretError(f"secret {spec!r}: the path must be absolute")
        if not path.exists():
            raise SecretError(f"secret {spec!r}: {path} does not exist")
        check_permissions(path)
        return _registered(Secret(_read(path, spec), spec))
    if kind == "credential":
        if "/" in rest or rest in (".", ".."):
            raise SecretError(f"secret {spec!r}: a credential name has no '/'")
        env = os.environ if environ is None else environ
        directory = env.get("CREDENTIALS_DIRECTORY")
        if not directory:
            raise SecretError(
                f"secret {spec!r}: $CREDENTIALS_DIRECTORY is not set; add "
                f"LoadCredential={rest}:/path/to/file to the unit (or use file:/path)"
            )
        path = Path(directory) / rest
        if not path.exists():
            raise SecretError(
                f"secret {spec!r}: no credential {rest!r} in $CREDENTIALS_DIRECTORY; add "
                f"LoadCredential={rest}:/path/to/file to the unit"
            )
        # systemd makes the credentials directory private to the service: no mode check.
        return _registered(Secret(_read(path, spec), spec))
    raise SecretError(f"secret {spec!r}: unknown kind {kind!r} (expected file: or credential:)")


def _redact(value: Any, keys: frozenset[str]) -> Any:
    if isinstance(value, Secret):
        return REDACTED
    if isinstance(value, Mapping):
        return {
            k: (REDACTED if _is_secret_key(k, keys) and v else _redact(v, keys))
            for k, v in value.items()
        }
    if isinstance(value, list | tuple):
        return type(value)(_redact(v, keys) for v in value)
    return value


def _is_secret_key(key: object, keys: frozenset[str]) -> bool:
    if not isinstance(key, str):
        return False
    low = key.lower()
    return low in keys or low.endswith(("_password", "_token", "_secret"))


def redact_mapping(data: Mapping[str, Any], keys: Iterable[str] = SECRET_KEYS) -> dict[str, Any]:
    """A copy of `data` (nested) with the values of secret keys and every Secret masked; for
    status files and settings dumps."""
    return _redact(dict(data), frozenset(keys))


class RedactSecrets:
    """structlog processor: masks secret keys (SECRET_KEYS and *_password/*_token/*_secret,
    nested too), every Secret value, and the exact text of registered secret values wherever
    it appears in a string (an exception message that quotes a URL with a token in it)."""

    def __init__(self, keys: Iterable[str] = SECRET_KEYS) -> None:
        self.keys = frozenset(keys)
        self._values: set[str] = set()

    def register(self, secret: Secret | str) -> None:
        value = secret.reveal() if isinstance(secret, Secret) else secret
        if len(value) >= 4:  # shorter values would mask ordinary words
            self._values.add(value)

    def _scrub(self, value: Any) -> Any:
        if isinstance(value, str):
            for secret in self._values:
                if secret in value:
                    value = value.replace(secret, REDACTED)
            return value
        if isinstance(value, Mapping):
            return {k: self._scrub(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return type(value)(self._scrub(v) for v in value)
        return value

    def __call__(
        self, logger: Any, method_name: str, event_dict: MutableMapping[str, Any]
    ) -> MutableMapping[str, Any]:
        for key, value in list(event_dict.items()):
            if _is_secret_key(key, self.keys) and value:
                event_dict[key] = REDACTED
            else:
                event_dict[key] = self._scrub(_redact(value, self.keys))
        return event_dict


redact_secrets = RedactSecrets()
"""The process-wide processor; `redact_secrets.register(secret)` after reading a secret."""


def _registered(secret: Secret) -> Secret:
    redact_secrets.register(secret)
    return secret


def spec_error(key: str, spec: str) -> str | None:
    """Why `spec` (the value of setting `key`) is not a secret spec, or None when it is one
    (or empty). Only the form is checked here: the file itself is read at start."""
    spec = spec.strip()
    if not spec:
        return None
    kind, sep, rest = spec.partition(":")
    if sep and rest and kind in ("file", "credential"):
        return None
    return (
        f"{key} holds a value, not a secret spec: put the secret in a 0600 file and write "
        f'{key} = "file:/etc/gyrogate/secrets/NAME" (or "credential:NAME" with '
        "LoadCredential= in the unit)"
    )


def spec_problem(key: str, spec: str, *, environ: Mapping[str, str] | None = None) -> str | None:
    """Why setting `key` with `spec` would stop the daemon at start, or None: the form, and for
    a file the same checks as reading it (absolute, present, a regular file, owner-only,
    readable). A credential is looked up only where $CREDENTIALS_DIRECTORY is set (under the
    systemd unit); elsewhere only its form can be checked. The settings call it at load, so
    `config check` and `run` refuse the same specs."""
    problem = spec_error(key, spec)
    if problem:
        return problem
    spec = spec.strip()
    if not spec:
        return None
    env = os.environ if environ is None else environ
    if spec.startswith("credential:") and not env.get("CREDENTIALS_DIRECTORY"):
        return None
    try:
        read_secret(spec, environ=env)
    except SecretError as exc:
        return f"{key}: {exc}"
    return None


def check_secret_setting(key: str, spec: Any) -> str | None:
    """`setting(check=...)` of a secret spec (see spec_problem)."""
    return spec_problem(key, str(spec))


def resolve_spec(key: str, spec: str, *, environ: Mapping[str, str] | None = None) -> str:
    """The secret text of setting `key` (read once, at start); "" for an empty spec.
    SecretError names the key and the reason."""
    problem = spec_error(key, spec)
    if problem:
        raise SecretError(problem)
    try:
        return read_secret(spec, environ=environ).reveal()
    except SecretError as exc:
        raise SecretError(f"{key}: {exc}") from None
