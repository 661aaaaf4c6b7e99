"""The supervisor's restart rule: a failed component is started again, an essential one that
keeps failing ends the daemon, and a stop ends them all."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

from gyrogate.daemon.supervisor import ESSENTIAL_FAILURES, Supervisor


class Flaky:
    """Fails its first `failures` runs, then runs until the stop."""

    def __init__(self, name: str, failures: int, stop: asyncio.Event, essential=False) -> None:
        self.name, self.essential = name, essential
        self.failures, self.runs, self._stop = failures, 0, stop

    async def run(self) -> None:
        self.runs += 1
        if self.runs <= self.failures:
            raise RuntimeError(f"failure {self.runs}")
        await self._stop.wait()

    def status(self) -> dict[str, Any]:
        return {"runs": self.runs}

    def apply(self, settings: Any) -> bool:
        return settings == "restart"


async def _supervised(components, until, timeout_s: float = 10.0):
    stop = components[0]._stop
    errors: list[str] = []
    fatal: list[str] = []

    async def sleep(s: float) -> bool:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), s)
        return stop.is_set()

    async with asyncio.TaskGroup() as tg:
        sup = Supervisor(
            tg,
            stopping=stop.is_set,
            sleep=sleep,
            on_error=errors.append,
            on_fatal=lambda why: (fatal.append(why), stop.set()),
            restart_first_s=0.01,
            restart_max_s=0.05,
        )
        for c in components:
            sup.start(c)
        async with asyncio.timeout(timeout_s):
            while not until(sup) and not stop.is_set():
                await asyncio.sleep(0.01)
        status = sup.status()
        restart = sup.apply("restart")
        stop.set()
    return status, errors, fatal, restart


def test_a_failed_component_is_restarted_and_the_others_go_on() -> None:
    async def main():
        stop = asyncio.Event()
        flaky = Flaky("gps", 3, stop)
        steady = Flaky("status", 0, stop)
        out = await _supervised([flaky, steady], lambda sup: flaky.runs == 4)
        return flaky, steady, out

    flaky, steady, (status, errors, fatal, restart) = asyncio.run(main())
    assert flaky.runs == 4 and steady.runs == 1
    assert status["gps"]["restarts"] == 3 and status["gps"]["running"]
    assert status["gps"]["last_error"] == "RuntimeError: failure 3"
    assert errors == [f"gps: RuntimeError: failure {n}" for n in (1, 2, 3)]
    assert fatal == [] and restart == ["gps", "status"]


def test_an_essential_component_that_keeps_failing_ends_the_daemon() -> None:
    async def main():
        stop = asyncio.Event()
        broken = Flaky("storage", 100, stop, essential=True)
        other = Flaky("gps", 0, stop)
        out = await _supervised([broken, other], lambda sup: False)
        return broken, out

    broken, (status, _errors, fatal, _) = asyncio.run(main())
    assert broken.runs == ESSENTIAL_FAILURES
    assert len(fatal) == 1 and fatal[0].startswith(f"storage failed {ESSENTIAL_FAILURES} times")
    assert not status["storage"]["running"]
