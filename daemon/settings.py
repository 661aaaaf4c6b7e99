"""The daemon's own settings section ([daemon] in the configuration file)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from gyrogate.settings import setting

REALTIME = "daemon (realtime, data ready)"


@dataclass(frozen=True)
class DaemonSettings:
    run_dir: str = setting(
        "",
        doc="where the status file goes; empty: $RUNTIME_DIRECTORY, else /run/gyrogate",
    )
    status_interval_s: float = setting(
        1.0,
        unit="s",
        doc="how often status.json and the systemd STATUS= line are refreshed",
        min=0.1,
        max=60.0,
    )
    state_save_interval_s: float = setting(
        60.0, unit="s", doc="how often the estimator's learned state is saved", min=1.0
    )
    heading_interval_s: float = setting(
        1.0, unit="s", doc="one heading record per this much sensor time", min=0.1, max=60.0
    )
    gps_silence_s: float = setting(
        3.0,
        unit="s",
        doc="no fix for this long (sensor time) and the GPS counts as silent",
        min=0.5,
    )
    gps_hold_s: float = setting(
        2.0,
        unit="s",
        doc="a block waits at most this long (sensor time) for the GPS fixes inside it "
        "before the estimator takes it",
        min=0.0,
        max=10.0,
    )
    reprobe_max_s: float = setting(
        5.0, unit="s", doc="longest wait between re-probes of a lost sensor", min=0.1
    )
    realtime_priority: int = setting(
        20, doc="SCHED_FIFO priority of the acquisition thread (0: do not ask)", min=0, max=99
    )
    data_ready_chip: str = setting(
        "",
        doc="gpiod chip of the line wired to the sensor's DIO1 (e.g. /dev/gpiochip0); "
        "empty: poll at deadlines",
    )
    data_ready_line: int = setting(-1, doc="gpiod line offset of DIO1 (-1: not wired)", min=-1)


def restart_needed(old: Any, new: Any) -> list[str]:
    """What changed between two GatewaySettings that is not live on SIGHUP: the sections a
    restart would apply (the devices, the estimator, the outputs, the data directory, the
    acquisition thread's scheduling)."""
    restart = [
        name
        for name in ("imu", "gps", "uplink", "gpsd", "estimator")
        if getattr(old, name, None) != getattr(new, name, None)
    ]
    if old.storage.data_dir != new.storage.data_dir:
        restart.append("storage.data_dir")
    if old.daemon.realtime_priority != new.daemon.realtime_priority or (
        old.daemon.data_ready_chip,
        old.daemon.data_ready_line,
    ) != (new.daemon.data_ready_chip, new.daemon.data_ready_line):
        restart.append(REALTIME)
    return restart


def live_part(old: Any, new: Any) -> Any:
    """`old` with what SIGHUP applies taken from `new`: log level, vehicle id,
    storage.max_bytes and the [daemon] intervals (not its realtime and data-ready keys)."""
    return replace(
        old,
        vehicle=new.vehicle,
        storage=replace(old.storage, max_bytes=new.storage.max_bytes),
        log=new.log,
        daemon=replace(
            new.daemon,
            realtime_priority=old.daemon.realtime_priority,
            data_ready_chip=old.daemon.data_ready_chip,
            data_ready_line=old.daemon.data_ready_line,
        ),
    )
