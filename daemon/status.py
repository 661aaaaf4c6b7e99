"""The status file the daemon publishes and `gyrogate status` reads.

One JSON object in `<run dir>/status.json`, replaced atomically (written to a temporary file
in the same directory, then renamed over the old one), so a reader sees the previous or the
new status, never half of one. The run directory is $RUNTIME_DIRECTORY under systemd
(RuntimeDirectory=gyrogate gives /run/gyrogate), /run/gyrogate otherwise, and the data
directory for `gyrogate run --sim`.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

from gyrogate.floats import finite_or_none

STATUS_NAME = "status.json"
DEFAULT_RUN_DIR = "/run/gyrogate"


def default_run_dir() -> Path:
    return Path(os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0] or DEFAULT_RUN_DIR)


def _clean(value: Any) -> Any:
    # JSON has no NaN: absent values travel as null.
    if isinstance(value, float):
        return finite_or_none(value)
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def write_atomic(path: Path, text: str, *, fsync: bool = False) -> None:
    """Replace `path` with `text` in one rename (fsync: also flush the data and the
    directory, for files that must survive a power cut)."""
    # A temporary file of its own per call: two writers in one process (a status write still
    # in its thread when the final one starts) must never share one, or the rename publishes
    # a file the other is still writing.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        # A full disk fails the write half-way: a left-over temporary file would hold on to
        # the very room the next attempt needs.
        tmp.unlink(missing_ok=True)
        raise
    if fsync:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def set_aside(path: Path, why: str) -> dict[str, Any]:
    """Rename a refused state file out of the way (`<name>.bad-<UTC stamp>`), so that it is
    refused once and kept for a look; the restore's status: restored false, the error (with
    the rename's, if it failed), where it went."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = path.with_name(f"{path.name}.bad-{stamp}")
    try:
        path.replace(aside)
    except OSError as exc:
        return {"restored": False, "error": f"{why} (not set aside: {exc})", "set_aside": None}
    return {"restored": False, "error": why, "set_aside": str(aside)}


def write_status(run_dir: Path, status: dict[str, Any]) -> Path:
    path = Path(run_dir) / STATUS_NAME
    write_atomic(path, json.dumps(_clean(status), indent=1, sort_keys=True))
    return path


def read_status(run_dir: Path) -> dict[str, Any]:
    """The last published status; FileNotFoundError when no daemon published here."""
    status: dict[str, Any] = json.loads((Path(run_dir) / STATUS_NAME).read_text(encoding="utf-8"))
    return status


def heading_text(heading_deg: float | None, digits: int = 1) -> str:
    """A heading for people: rounded, then wrapped, so 359.96 reads 0.0 and never 360.0."""
    if heading_deg is None or not math.isfinite(heading_deg):
        return "-"
    return f"{round(heading_deg, digits) % 360.0:.{digits}f}"


def status_line(s: dict[str, Any]) -> str:
    """The short form for systemd's STATUS= and the console: rate, missed, backlog."""
    acq = s.get("acquisition", {})
    est = s.get("estimate", {})
    heading = est.get("heading_deg")
    return (
        f"{acq.get('rate_hz') or 0:.1f} Hz, missed {acq.get('missed', 0)}, "
        f"backlog {s.get('outbox', {}).get('backlog', 0)}, "
        f"heading {heading_text(heading)}, "
        f"imu {s.get('sensor', {}).get('state', '?')}, gps {s.get('gps', {}).get('state', '?')}"
    )
