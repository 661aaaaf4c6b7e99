"""The [storage] section: where the recording goes and how large it may grow."""

from __future__ import annotations

from dataclasses import dataclass

from gyrogate.settings import setting


@dataclass(frozen=True)
class StorageSettings:
    data_dir: str = setting("/var/lib/gyrogate", doc="where the database and state live")
    max_bytes: int = setting(
        2_000_000_000,
        unit="bytes",
        doc="retention bound for the database",
        min=1_000_000,
        live=True,
    )
