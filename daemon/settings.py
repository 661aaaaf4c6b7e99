"""The daemon's own settings section ([daemon] in the configuration file)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

from gyrogate.settings import apply_live, setting

_S = TypeVar("_S")  # a settings dataclass (a ServiceSettings)

REALTIME_KEYS = ("daemon.realtime_priority", "daemon.data_ready_chip", "daemon.data_ready_line")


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
        live=True,
    )
    state_save_interval_s: float = setting(
        60.0, unit="s", doc="how often the estimator's learned state is saved", min=1.0, live=True
    )
    heading_interval_s: float = setting(
        1.0,
        unit="s",
        doc="one heading record per this much sensor time",
        min=0.1,
        max=60.0,
        live=True,
    )
    gps_silence_s: float = setting(
        3.0,
        unit="s",
        doc="no fix for this long (sensor time) and the GPS counts as silent",
        min=0.5,
        live=True,
    )
    gps_hold_s: float = setting(
        2.0,
        unit="s",
        doc="a block waits at most this long (sensor time) for the GPS fixes inside it "
        "before the estimator takes it",
        min=0.0,
        max=10.0,
        live=True,
    )
    reprobe_max_s: float = setting(
        5.0, unit="s", doc="longest wait between re-probes of a lost sensor", min=0.1, live=True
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


def restart_needed(old: _S, new: _S) -> list[str]:
    """The key paths that changed between two settings of the service and are not declared live
    (`live=True` in their field's metadata): a restart applies them."""
    return apply_live(old, new)[1]


def needs_realtime_restart(changed: list[str]) -> bool:
    """Whether the acquisition thread's scheduling or data-ready wiring is among `changed`."""
    return any(path in REALTIME_KEYS for path in changed)
