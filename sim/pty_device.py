"""A device emulator on the master side of a pseudo-terminal.

The driver opens the slave path (`.port`) with pyserial exactly as it opens a UART on the car;
the emulator reads what the driver sends and writes the device's output on the master side,
from its own threads. This base owns what every such emulator shares: the pty (raw, so the
line discipline neither echoes nor translates), the life cycle of the threads, and reading
and writing the master without blocking shutdown.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import tty
from collections.abc import Callable, Sequence
from typing import Self

# How long a thread waits on the pty before it looks at the stop flag again.
POLL_S = 0.05


class PtyDevice:
    """Subclasses name their threads in `_thread_targets` and wake them in `_wake_threads`.

    raw_master: also put the master side in raw mode (a device that is sent binary and must
    not have the master's line discipline translate its output).
    """

    def __init__(self, *, raw_master: bool = False) -> None:
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        if raw_master:
            tty.setraw(self._master)
        self.port: str = os.ttyname(self._slave)

    # --- what a device defines ---

    def _thread_targets(self) -> Sequence[tuple[Callable[[], None], str]]:
        """(function, thread name) of each thread `start()` runs."""
        raise NotImplementedError

    def _wake_threads(self) -> None:
        """Called by `close()` after the stop flag is set: wake threads blocked on other
        events than the pty."""

    # --- life cycle ---

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        if self._threads:
            return
        for target, name in self._thread_targets():
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def close(self) -> None:
        self._stop.set()
        self._wake_threads()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads.clear()
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    # --- the master side ---

    def _read_master(self) -> bytes | None:
        """What the driver wrote, b"" when nothing came within `POLL_S`, None once stopping."""
        if self._stop.is_set():
            return None
        try:
            ready, _, _ = select.select([self._master], [], [], POLL_S)
            if not ready:
                return b""
            return os.read(self._master, 4096)
        except BlockingIOError:
            return b""
        except (OSError, ValueError):
            # EIO while no process has the slave open; EBADF or a closed fd (-1) on shutdown.
            return None if self._stop.wait(POLL_S) else b""

    def _write_master(self, data: bytes, *, wait: bool) -> int:
        """Writes `data`; returns how many bytes went out. When the pty's buffer is full (the
        driver is not reading), `wait` keeps trying until stopping, as a UART with flow
        control would; otherwise the rest is dropped, as a receiver's full transmit buffer
        drops it."""
        view = memoryview(data)
        written = 0
        while view and self._master >= 0:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                if not wait or self._stop.is_set():
                    break
                with contextlib.suppress(OSError, ValueError):
                    select.select([], [self._master], [], POLL_S)
                continue
            except OSError:
                break
            written += n
            view = view[n:]
        return written
