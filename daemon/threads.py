"""The daemon's threads and the rule they follow, in one place.

Every thread the daemon starts has a `gyrogate-` name, so that `top -H` and py-spy show
who spends what (name_os_thread passes it to the kernel, which keeps 15 characters):

- `gyrogate-acq`: the SPI poll (daemon/acquisition.py);
- `gyrogate-store`: the one thread that touches the BlockStore (StorageExecutor);
- `gyrogate-io`: short blocking calls off the event loop (device probes, the GPS port,
  status and state files), never the store;
- the emulators' threads (`gyrogate-gps-emu-*`, in sim/) when running on them (in the
  kernel they keep the name of the `gyrogate-io` thread that opened the devices).

The rule: the storage thread is the only one that calls the BlockStore. `GuardedStore`
checks it on every method call when `GYROGATE_CHECK_THREADS=1` (the tests set it); a call
from another thread is counted in `violations`, logged, and raised as `ThreadRuleError`.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import os
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar, TypeVarTuple, cast

from gyrogate.log import get_logger

if TYPE_CHECKING:
    from gyrogate.storage import BlockStore

_T = TypeVar("_T")
_Ts = TypeVarTuple("_Ts")

log = get_logger("gyrogate.daemon.threads")

PREFIX = "gyrogate-"
ACQ_THREAD = "gyrogate-acq"
STORE_THREAD = "gyrogate-store"
IO_THREAD = "gyrogate-io"
CHECK_ENV = "GYROGATE_CHECK_THREADS"
IO_WORKERS = 4  # probe, GPS port, status and state writes at once, never more


class ThreadRuleError(AssertionError):
    """A BlockStore method called off the storage thread."""


def name_os_thread() -> None:
    """Give the calling thread its Python name in the kernel too (what `top -H` and `ps -L`
    show; Python does not pass it on), cut to the 15 characters the kernel keeps."""
    name = threading.current_thread().name[:15]
    try:
        with open(f"/proc/self/task/{threading.get_native_id()}/comm", "w") as comm:
            comm.write(name)
    except OSError:  # no /proc (not Linux): py-spy still shows the Python name
        log.debug("threads.os_name_not_set", thread=name)


def checks_enabled() -> bool:
    return os.environ.get(CHECK_ENV) == "1"


def on_store_thread() -> bool:
    return threading.current_thread().name.startswith(STORE_THREAD)


class GuardedStore:
    """The BlockStore as the daemon holds it: attribute reads and writes go through; a
    method call off the storage thread breaks the rule (checked when enabled)."""

    def __init__(self, store: BlockStore, *, check: bool | None = None) -> None:
        object.__setattr__(self, "_store", store)
        object.__setattr__(self, "_check", checks_enabled() if check is None else check)
        object.__setattr__(self, "violations", [])
        object.__setattr__(self, "calls", 0)

    @property
    def wrapped(self) -> BlockStore:
        return cast("BlockStore", self._store)

    def as_store(self) -> BlockStore:
        """This guard where a BlockStore is expected: every attribute of the store reads
        through it, so the daemon's code is checked against BlockStore's types."""
        return cast("BlockStore", self)

    def __getattr__(self, name: str) -> Any:
        value = getattr(self._store, name)
        if not self._check or not callable(value):
            return value

        def checked(*args: Any, **kwargs: Any) -> Any:
            if not on_store_thread():
                where = threading.current_thread().name
                self.violations.append((name, where))
                log.error("threads.rule_broken", call=f"BlockStore.{name}", thread=where)
                raise ThreadRuleError(f"BlockStore.{name} called on thread {where!r}")
            object.__setattr__(self, "calls", self.calls + 1)
            return value(*args, **kwargs)

        return checked

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._store, name, value)


class StorageExecutor:
    """The single storage thread and the bounded wait on it.

    deadline_s: returns the monotonic time by which everything must have stopped, or None
    while running; a wait begun before a stop request still ends by that deadline."""

    def __init__(self, deadline_s: Callable[[], float | None] = lambda: None) -> None:
        self._pool = concurrent.futures.ThreadPoolExecutor(
            1, thread_name_prefix=STORE_THREAD, initializer=name_os_thread
        )
        self._deadline_s = deadline_s

    def submit(self, fn: Callable[[*_Ts], _T], *args: *_Ts) -> asyncio.Future[_T]:
        """fn(*args) queued for the storage thread, as an asyncio future (for callbacks)."""
        return asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    async def call(
        self,
        fn: Callable[[*_Ts], _T],
        *args: *_Ts,
        timeout_s: float = 10.0,
        keep_s: float = 2.5,
    ) -> _T:
        """fn(*args) in the storage thread; once stopping, bounded by the stop deadline less
        keep_s (the state, the status and the closing come after)."""
        fut = self.submit(fn, *args)
        t_start_s = time.monotonic()
        # Polled, not one wait_for: a wait begun before a stop request must end by the stop
        # deadline too, not run out the timeout it began with.
        try:
            while True:
                end_s = t_start_s + timeout_s
                stop_s = self._deadline_s()
                if stop_s is not None:
                    end_s = min(end_s, max(stop_s - keep_s, t_start_s + 0.05))
                left_s = end_s - time.monotonic()
                if left_s <= 0:
                    raise TimeoutError(f"storage thread: no answer within {timeout_s:g} s")
                done, _ = await asyncio.wait({fut}, timeout=min(left_s, 0.25))
                if done:
                    return fut.result()
        except BaseException:
            # Called off if it has not started (a stop, a timeout); the caller goes on.
            fut.cancel()
            raise

    def shutdown(self, join_s: float = 0.0) -> None:
        _shutdown(self._pool, join_s)


def _shutdown(pool: concurrent.futures.ThreadPoolExecutor, join_s: float) -> None:
    """Stop the pool without waiting for a call that is stuck (a held database lock, a
    wedged port): its idle threads are given join_s in all to end, a stuck one is left to
    the process's exit."""
    pool.shutdown(wait=False, cancel_futures=True)
    deadline_s = time.monotonic() + join_s
    for thread in list(getattr(pool, "_threads", ())):
        thread.join(max(0.0, deadline_s - time.monotonic()))


class IoExecutor:
    """Blocking calls that are not the store's, on `gyrogate-io` threads."""

    def __init__(self) -> None:
        self._pool = concurrent.futures.ThreadPoolExecutor(
            IO_WORKERS, thread_name_prefix=IO_THREAD, initializer=name_os_thread
        )

    async def run(
        self, fn: Callable[[*_Ts], _T], *args: *_Ts, timeout_s: float | None = None
    ) -> _T:
        fut = asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)
        if timeout_s is None:
            return await fut
        return await asyncio.wait_for(fut, timeout_s)

    def shutdown(self, join_s: float = 0.0) -> None:
        _shutdown(self._pool, join_s)
