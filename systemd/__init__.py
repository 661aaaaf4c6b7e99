"""The systemd units, sysusers.d/tmpfiles.d files, udev rules and the example configuration,
shipped as package data for `gyrogate install-service` (gyrogate.commands.install)."""

from __future__ import annotations

from importlib import resources
from importlib.resources.abc import Traversable


def data_file(name: str) -> Traversable:
    """One of the shipped files by name (e.g. "gyrogate.service")."""
    return resources.files(__name__).joinpath(name)
