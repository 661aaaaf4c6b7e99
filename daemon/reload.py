"""SIGHUP: the configuration reread, what is live applied, the rest reported.

Live are the fields declared `live=True` (log level, vehicle id, storage.max_bytes, the
[daemon] intervals); each component takes what it can and says whether the rest needs a
restart (`apply(settings) -> needs_restart`). Nothing that is not live is applied: it is
logged (`daemon.reloaded`, `needs_restart`), and systemd is told RELOADING=1 then READY=1.
A file that does not load keeps the old settings, in status (`errors`) and the log.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from gyrogate.log import configure_logging, get_logger
from gyrogate.settings import ConfigError, apply_live

if TYPE_CHECKING:
    from gyrogate.daemon.sdnotify import Notifier
    from gyrogate.daemon.service_settings import ServiceSettings
    from gyrogate.daemon.supervisor import Supervisor

log = get_logger("gyrogate.daemon")


def reload_settings(
    old: ServiceSettings,
    load: Callable[[], ServiceSettings],
    supervisor: Supervisor | None,
    notifier: Notifier,
    on_error: Callable[[str], None],
) -> ServiceSettings:
    """The settings to run with after a reload: `old` with the live fields of `load()`."""
    notifier.notify("RELOADING=1", f"MONOTONIC_USEC={time.clock_gettime_ns(1) // 1000}")
    try:
        new = load()
    except ConfigError as exc:
        on_error(f"reload failed: {exc}")
        log.error("daemon.reload_failed", error=str(exc), note="keeping the old settings")
        notifier.ready()
        return old
    configure_logging(new.log.level)
    # One comparison: the live fields to run with and the key paths waiting for a restart;
    # the components compare against the settings still in force before they change.
    merged, restart = apply_live(old, new)
    components = supervisor.apply(new) if supervisor is not None else []
    log.info("daemon.reloaded", needs_restart=restart or None, components=components or None)
    notifier.ready()
    return merged
