"""Components and the rule that keeps them running.

A component is one part of the daemon with

    name: str; essential: bool
    async run() -> None          # runs until the stop; may raise
    status() -> dict             # its sections of status.json, by top-level key
    apply(settings) -> bool      # SIGHUP: take what is live; True when the rest needs a restart
    stop_steps() -> [StopStep]   # its part of the stop, by phase (daemon/stopping.py)

The restart rule (daemon/README.md, docs/design.md): a component whose run() raises (or
returns before the stop) is logged (`component.failed`, with its error), counted in status
(`components.<name>.restarts`) and started again after a backoff (0.5 s doubling to 30 s,
+-20 % jitter; back to 0.5 s once it ran a minute). An essential component (the sensor,
the estimator, the storage writer) that fails 5 times in a row without running a minute in
between ends the daemon with exit code 1, so that systemd's Restart= starts a fresh
process; the others (GPS, uplink, gpsd, status, watchdog) are restarted for as long as the
daemon runs. A component is never left dead.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

from gyrogate.backoff import Backoff
from gyrogate.log import get_logger

if TYPE_CHECKING:
    from gyrogate.daemon.service_settings import ServiceSettings
    from gyrogate.daemon.stopping import StopStep

log = get_logger("gyrogate.daemon.supervisor")

_T = TypeVar("_T")

RESTART_FIRST_S = 0.5
RESTART_MAX_S = 30.0
HEALTHY_RUN_S = 60.0  # a run this long resets the backoff and the failure count
ESSENTIAL_FAILURES = 5  # in a row, each run shorter than HEALTHY_RUN_S: the daemon ends


async def until_end(
    queue: asyncio.Queue[_T | None], over: Callable[[], bool], poll_s: float
) -> AsyncIterator[_T]:
    """The items of `queue` up to its None (the end a producer puts behind its last item),
    or until `over()` is true while the queue is idle (no producer is left to put the end):
    a component's input loop that never outlives the stop."""
    while True:
        try:
            item = await asyncio.wait_for(queue.get(), poll_s)
        except TimeoutError:
            if over():
                return
            continue
        if item is None:
            return
        yield item


class Component(Protocol):
    name: str
    essential: bool

    async def run(self) -> None: ...
    def status(self) -> dict[str, Any]: ...
    def apply(self, settings: ServiceSettings) -> bool: ...
    def stop_steps(self) -> list[StopStep]: ...


def status_sections(components: Iterable[Component]) -> dict[str, Any]:
    """The components' sections of status.json, in their order; two that give the same
    key share one section (the storage writer's `outbox` and the estimator's policy in it)."""
    out: dict[str, Any] = {}
    for c in components:
        for key, section in c.status().items():
            was = out.get(key)
            if isinstance(was, dict) and isinstance(section, dict):
                out[key] = {**was, **section}
            else:
                out[key] = section
    return out


@dataclass
class _Record:
    running: bool = False
    restarts: int = 0
    failures_in_row: int = 0
    last_error: str | None = None
    last_error_unix_s: float | None = None
    backoff: Backoff = field(default_factory=lambda: Backoff(RESTART_FIRST_S, RESTART_MAX_S))


class Supervisor:
    """Runs components in one TaskGroup under the restart rule.

    stopping: True once the daemon stops (a run that ends then is not a failure).
    sleep: waits the given seconds or until the stop; True when stopping.
    on_error: records an error for status (`errors`).
    on_fatal: an essential component failed for good: the daemon ends (exit code 1).
    restart_first_s, restart_max_s: the restart backoff (tests shorten it).
    """

    def __init__(
        self,
        tg: asyncio.TaskGroup,
        *,
        stopping: Callable[[], bool],
        sleep: Callable[[float], Awaitable[bool]],
        on_error: Callable[[str], None],
        on_fatal: Callable[[str], None],
        restart_first_s: float = RESTART_FIRST_S,
        restart_max_s: float = RESTART_MAX_S,
    ) -> None:
        self._tg = tg
        self._first_s, self._max_s = restart_first_s, restart_max_s
        self._stopping = stopping
        self._sleep = sleep
        self._on_error = on_error
        self._on_fatal = on_fatal
        self.components: dict[str, Component] = {}
        self._records: dict[str, _Record] = {}
        self.tasks: dict[str, asyncio.Task[None]] = {}

    def start(self, component: Component) -> asyncio.Task[None]:
        self.components[component.name] = component
        self._records[component.name] = _Record(backoff=Backoff(self._first_s, self._max_s))
        task = self._tg.create_task(self._keep(component), name=component.name)
        self.tasks[component.name] = task
        return task

    async def _keep(self, c: Component) -> None:
        rec = self._records[c.name]
        while True:
            t_start_s = time.monotonic()
            rec.running = True
            try:
                await c.run()
                error = None if self._stopping() else "run() returned before the stop"
            except Exception as exc:  # a bug in one component: reported, then restarted
                error = f"{type(exc).__name__}: {exc}"
                log.exception("component.failed_trace", component=c.name)
            finally:
                rec.running = False
            if error is None:
                return
            if time.monotonic() - t_start_s >= HEALTHY_RUN_S:
                rec.backoff.reset()
                rec.failures_in_row = 0
            rec.failures_in_row += 1
            rec.last_error, rec.last_error_unix_s = error, time.time()
            self._on_error(f"{c.name}: {error}")
            if self._stopping():
                return
            if c.essential and rec.failures_in_row >= ESSENTIAL_FAILURES:
                log.error("component.gave_up", component=c.name, failures=rec.failures_in_row)
                self._on_fatal(f"{c.name} failed {rec.failures_in_row} times: {error}")
                return
            delay_s = rec.backoff.next_delay_s()
            rec.restarts += 1
            log.error(
                "component.failed",
                component=c.name,
                error=error,
                restarts=rec.restarts,
                restart_in_s=round(delay_s, 3),
            )
            if await self._sleep(delay_s):
                return

    def status(self) -> dict[str, Any]:
        return {
            name: {
                "running": r.running,
                "restarts": r.restarts,
                "last_error": r.last_error,
                "last_error_unix_s": r.last_error_unix_s,
            }
            for name, r in self._records.items()
        }

    async def cancel(self, name: str, wait_s: float = 0.0) -> None:
        """At the stop: cancel a component's task (one that may be blocked where the stop
        cannot reach it), waiting up to wait_s for it to end."""
        task = self.tasks.get(name)
        if task is None or task.done():
            return
        task.cancel()
        if wait_s > 0:
            with contextlib.suppress(asyncio.CancelledError, TimeoutError):
                await asyncio.wait_for(asyncio.shield(task), wait_s)

    def apply(self, settings: ServiceSettings) -> list[str]:
        """Each component takes the new settings; the names of those that need a restart."""
        return [name for name, c in self.components.items() if c.apply(settings)]
