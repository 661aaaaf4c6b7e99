"""The hard/soft-iron calibration file that `gyrogate calibrate mag` writes and the daemon,
`replay` and `report` read: one loader, whose reasons `config check` reports too."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from gyrogate.errors import UsageError


def load_mag_calibration(path: str | Path) -> tuple[list[float], list[list[float]]]:
    """(hard_iron_gauss (3,), soft_iron (3, 3)) from a calibration JSON file; UsageError with
    the reason if the file is missing, not JSON, or has the wrong shapes. `soft_iron` defaults
    to the identity, `hard_iron_gauss` to zero."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: not a JSON calibration file ({exc})") from None
    if not isinstance(doc, dict):
        raise UsageError(f"{path}: expected a JSON object with hard_iron_gauss and soft_iron")
    if "hard_iron_gauss" not in doc and "soft_iron" not in doc:
        raise UsageError(f"{path}: neither hard_iron_gauss nor soft_iron in it")
    hard = doc.get("hard_iron_gauss", [0.0, 0.0, 0.0])
    soft = doc.get("soft_iron", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])

    def numbers(row: Any, n: int, what: str) -> list[float]:
        if (
            not isinstance(row, list)
            or len(row) != n
            or not all(isinstance(v, int | float) and math.isfinite(v) for v in row)
        ):
            raise UsageError(f"{path}: {what} must be {n} finite numbers, got {row!r}")
        return [float(v) for v in row]

    hard_iron = numbers(hard, 3, "hard_iron_gauss")
    if not isinstance(soft, list) or len(soft) != 3:
        raise UsageError(f"{path}: soft_iron must be a 3x3 list of lists, got {soft!r}")
    soft_iron = [numbers(r, 3, "each soft_iron row") for r in soft]
    return hard_iron, soft_iron


def mag_calibration_problem(path: Any) -> str | None:
    """Why `path` is not a usable calibration file (a setting's check), or None."""
    if path is None:
        return None
    try:
        load_mag_calibration(path)
    except UsageError as exc:
        return str(exc)
    return None
