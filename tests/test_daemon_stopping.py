"""The stop as data: the phase order, the budgets from one deadline, the closing that runs
whatever happened; the components' status sections merged."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from gyrogate.daemon.stopping import (
    CLOSING_PHASES,
    STOP_BUDGET_S,
    STOP_PHASES,
    StopClock,
    StopStep,
    run_stop,
)
from gyrogate.daemon.supervisor import status_sections


def _recorder(done: list[str], name: str, fail: bool = False):
    async def step(budget_s: float) -> None:
        done.append(name)
        if fail:
            raise RuntimeError(f"{name} failed")

    return step


def test_steps_run_in_the_phase_order_with_the_join_after_the_halt() -> None:
    done: list[str] = []
    # given out of order, as components would give them
    steps = [StopStep(p, _recorder(done, p), timeout_s=1.0) for p in reversed(STOP_PHASES)]

    async def join() -> None:
        done.append("join")

    ok = asyncio.run(run_stop(steps, StopClock(), join, lambda: done.append("joined")))
    assert ok
    assert done == ["halt", "join", "joined", *STOP_PHASES[1:]]


def test_a_failing_step_leaves_exit_code_1_and_the_closing_still_runs() -> None:
    done: list[str] = []
    steps = [
        StopStep("commit", _recorder(done, "commit", fail=True), timeout_s=1.0),
        StopStep("publish", _recorder(done, "publish"), timeout_s=1.0),
        *(StopStep(p, _recorder(done, p), timeout_s=1.0) for p in CLOSING_PHASES),
    ]

    ok = asyncio.run(run_stop(steps, StopClock(), _nothing, lambda: None))
    assert not ok
    assert done == ["commit", *CLOSING_PHASES]  # the rest of the finish is skipped


def test_steps_marked_together_share_one_budget_and_run_side_by_side() -> None:
    both_in = asyncio.Event()
    seen: list[float] = []
    entered = 0

    async def save(budget_s: float) -> None:
        nonlocal entered
        seen.append(budget_s)
        entered += 1
        if entered == 2:
            both_in.set()
        await asyncio.wait_for(both_in.wait(), 60.0)  # one alone would wait for ever

    steps = [StopStep("save", save, timeout_s=5.0, keep_s=2.0, together=True) for _ in (1, 2)]

    async def main() -> bool:
        clock = StopClock()
        clock.request()
        return await run_stop(steps, clock, _nothing, lambda: None)

    assert asyncio.run(main())
    assert len(seen) == 2 and seen[0] == seen[1]
    assert 0.0 < seen[0] <= 5.0


def test_the_budget_is_what_is_left_of_one_deadline_less_what_later_steps_keep() -> None:
    async def main() -> None:
        clock = StopClock()
        assert clock.bounded_s(30.0, keep_s=1.0) == 30.0  # not stopping: the step's own
        clock.request()
        assert clock.deadline_s is not None
        assert 0.05 <= clock.bounded_s(30.0, keep_s=1.0) <= STOP_BUDGET_S - 1.0
        assert clock.bounded_s(0.5) <= 0.5
        first = clock.deadline_s
        clock.request()  # a second request keeps the deadline
        assert clock.deadline_s == first
        assert clock.stopping.is_set()

    asyncio.run(main())


def test_a_stop_request_during_the_drain_ends_it() -> None:
    async def main() -> None:
        clock = StopClock()
        clock.request(drain_s=600.0)
        assert clock.deadline_s is not None
        long_deadline = clock.deadline_s

        async def drain(abort: asyncio.Event) -> None:
            clock.request()  # SIGTERM while draining
            await asyncio.wait_for(abort.wait(), 60.0)

        await clock.drain(drain)
        assert clock.deadline_s < long_deadline
        assert not clock.draining

    asyncio.run(main())


def test_a_step_in_an_unknown_phase_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown phase"):
        StopStep("later", _recorder([], "x"), timeout_s=1.0)


class _Part:
    def __init__(self, sections: dict[str, Any]) -> None:
        self.sections = sections

    def status(self) -> dict[str, Any]:
        return self.sections


def test_status_sections_with_the_same_key_share_one_section() -> None:
    parts = [
        _Part({"storage": {"used_bytes": 1}, "outbox": {"backlog": 3}}),
        _Part({"estimate": {"heading_deg": 10.0}, "outbox": {"policy": None}}),
    ]
    assert status_sections(parts) == {  # type: ignore[arg-type]
        "storage": {"used_bytes": 1},
        "outbox": {"backlog": 3, "policy": None},
        "estimate": {"heading_deg": 10.0},
    }


async def _nothing() -> None:
    pass
