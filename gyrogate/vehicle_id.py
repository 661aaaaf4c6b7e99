"""The rule for a vehicle identifier, shared by the gateway and the fleet server.

A vehicle id is one MQTT topic level and one URL path segment, so it may not hold a
separator or a wildcard (`/`, `+`, `#`), and it is bounded to fit the fleet database's
`varchar(64)`. The gateway refuses a bad id at configuration time; the fleet rejects it on
ingest with the reason `bad_vehicle`. Both sides call `vehicle_id_problem`, so the two can
never disagree. `VehicleSettings` is the `[vehicle]` section that holds the gateway's id.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from gyrogate.settings import checked_by, setting

VEHICLE_ID_MAX_LEN = 64
VEHICLE_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def vehicle_id_problem(value: object) -> str | None:
    """None when `value` is a valid vehicle id, else a short reason fit for a user."""
    if not isinstance(value, str):
        return f"a vehicle id is a string, not {type(value).__name__}"
    if not value:
        return "a vehicle id may not be empty"
    if len(value) > VEHICLE_ID_MAX_LEN:
        return f"a vehicle id has at most {VEHICLE_ID_MAX_LEN} characters, this one {len(value)}"
    if not VEHICLE_ID_RE.fullmatch(value):
        return (
            f"{value[:80]!r} is not a vehicle id: letters, digits, '.', '_' and '-' only,"
            " starting with a letter or digit"
        )
    return None


def is_vehicle_id(value: object) -> bool:
    return vehicle_id_problem(value) is None


@dataclass(frozen=True)
class VehicleSettings:
    """[vehicle] of the gateway's configuration."""

    # The fleet applies the same rule (bad_vehicle): a bad id would lose every record.
    id: str = setting(
        "car-001",
        doc="vehicle identifier used in records and MQTT topics",
        check=checked_by(vehicle_id_problem),
        live=True,
    )
