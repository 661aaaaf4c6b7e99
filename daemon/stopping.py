"""The stop: one deadline, and the components' stop steps in an order given as data.

A stop request (SIGTERM, SIGINT, the end of a `--duration` run, an essential component that
failed for good) starts one deadline, STOP_BUDGET_S from the request (with `--drain-s` after
the duration, the drain on top). Each component contributes `StopStep`s, each in one of
STOP_PHASES; the service runs the phases in that order and gives each step what is left of
the deadline less what the later steps need (`keep_s`), at most its own `timeout_s`. A step
decides itself how to honour its budget (a bounded wait, a thread join): a wait cut short in
the middle could lose a record the step was about to store.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass

from gyrogate.log import get_logger

log = get_logger("gyrogate.daemon")

# From a stop request to the exit, everything included: under systemd's TimeoutStopSec=10s
# (systemd/gyrogate.service), with room for the interpreter's own exit.
STOP_BUDGET_S = 6.5

# The order of the stop, in three parts: while the components' tasks still run (their input
# ends, so that they can), after their TaskGroup ended, and whatever happened before (a step
# that raised, a start that failed half way).
HALT_PHASES = ("halt",)  # the sensor's probe or acquisition (its partial block handed on), GPS
FINISH_PHASES = (
    "flush",  # the last, partial interval's records and the driving events still open
    "commit",  # the records still waiting, then everything queued for the storage thread
    "save",  # the learned-state files, together
    "drain",  # after a --duration run with --drain-s: the outbox, until acknowledged
    "publish",  # the repeat summaries and the last status.json
)
CLOSING_PHASES = (
    "disconnect",  # the uplink (its MQTT goodbye) and the gpsd server
    "close",  # the GPS port and the recorder's file
    "release",  # what every component used: the store, then the devices and the threads
)
STOP_PHASES = HALT_PHASES + FINISH_PHASES + CLOSING_PHASES


@dataclass(frozen=True)
class StopStep:
    """phase: one of STOP_PHASES. run(budget_s): the step. timeout_s: the longest it may
    take. keep_s: of the deadline, what the steps after it need. together: run beside the
    phase's other such steps (under the first one's budget) instead of in turn."""

    phase: str
    run: Callable[[float], Awaitable[None]]
    timeout_s: float
    keep_s: float = 0.0
    together: bool = False

    def __post_init__(self) -> None:
        if self.phase not in STOP_PHASES:
            raise ValueError(f"stop step in an unknown phase {self.phase!r}")


class StopClock:
    """The stop's one deadline, and the drain that may come before the end of it."""

    def __init__(self) -> None:
        self.deadline_s: float | None = None  # monotonic; None while running
        self.stopping = asyncio.Event()
        self.draining = False
        self.drain_abort = asyncio.Event()

    def request(self, drain_s: float = 0.0) -> None:
        """A stop request: the deadline is set by the first one (drain_s on top); one that
        comes during the drain ends the drain and leaves the usual budget from now."""
        now = time.monotonic()
        if self.deadline_s is None:
            self.deadline_s = now + STOP_BUDGET_S + drain_s
            log.info("daemon.stopping", budget_s=STOP_BUDGET_S + drain_s)
        elif self.draining:
            self.deadline_s = min(self.deadline_s, now + STOP_BUDGET_S)
        if self.draining:
            self.drain_abort.set()
        self.stopping.set()

    def bounded_s(self, timeout_s: float, keep_s: float = 0.0) -> float:
        """timeout_s, or less once stopping: what is left to the deadline after keep_s for
        the steps that follow (at least a moment, so a step can still finish)."""
        if self.deadline_s is None:
            return timeout_s
        return min(timeout_s, max(0.05, self.deadline_s - keep_s - time.monotonic()))

    async def drain(self, run: Callable[[asyncio.Event], Awaitable[None]]) -> None:
        """run(abort) as the drain: a stop request meanwhile sets abort and shortens the
        deadline."""
        self.draining = True
        try:
            await run(self.drain_abort)
        finally:
            self.draining = False


async def run_phases(phases: Iterable[str], steps: Iterable[StopStep], clock: StopClock) -> None:
    """The steps of `phases`, phase by phase in STOP_PHASES order, each phase's steps in the
    order given (those marked `together` side by side)."""
    wanted = set(phases)
    todo = list(steps)
    for phase in STOP_PHASES:
        if phase not in wanted:
            continue
        mine = [s for s in todo if s.phase == phase]
        together = [s for s in mine if s.together]
        if together:
            budget_s = clock.bounded_s(together[0].timeout_s, together[0].keep_s)
            await asyncio.gather(*(s.run(budget_s) for s in together))
        for step in mine:
            if not step.together:
                await step.run(clock.bounded_s(step.timeout_s, step.keep_s))


async def run_stop(
    steps: list[StopStep],
    clock: StopClock,
    join: Callable[[], Awaitable[object]],
    on_joined: Callable[[], object],
) -> bool:
    """The whole stop: the halt, join() (the components' TaskGroup), on_joined() (systemd's
    STOPPING=1), the finishing phases, then the closing ones whatever happened. False when a
    finishing step raised (logged with its traceback; the daemon then exits with 1)."""
    ok = True
    try:
        await run_phases(HALT_PHASES, steps, clock)
        await join()
    finally:
        on_joined()
        try:
            await run_phases(FINISH_PHASES, steps, clock)
        except Exception as exc:  # the closing below must still run: logged, exit code 1
            log.exception("daemon.shutdown_error", error=str(exc))
            ok = False
        finally:
            await run_phases(CLOSING_PHASES, steps, clock)
    return ok
