"""Running a device emulator on its own: `python -m gyrogate.sim.gps`, `... .leon_g100`.

The process starts the emulator, prints the path of its pseudo-terminal as the first line of
standard output (so a script or a test can read it), a hint on standard error, and serves
until SIGINT (Ctrl-C) or SIGTERM, then closes the pty.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable
from typing import Protocol

from gyrogate.errors import UsageError
from gyrogate.sim.clock import Clock, RealClock, ScaledClock


class Emulator(Protocol):
    port: str

    def start(self) -> None: ...

    def close(self) -> None: ...


def clock_for(speed: float) -> Clock:
    if speed <= 0:
        raise UsageError(f"--speed {speed:g}: must be positive")
    return RealClock() if speed == 1.0 else ScaledClock(speed)


def serve(emulator: Emulator, hint: str) -> int:
    """Start `emulator`, print its pty, block until SIGINT/SIGTERM, close it; exit status."""
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    emulator.start()
    try:
        print(emulator.port, flush=True)
        print(hint.format(port=emulator.port), file=sys.stderr, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        emulator.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def main(
    module: str,
    description: str,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    build: Callable[[argparse.Namespace], tuple[Emulator, str]],
    argv: list[str] | None = None,
) -> int:
    """The `python -m <module>` of one emulator: its own options (`add_arguments`) plus
    --speed and --seed; `build(args)` makes the emulator and the hint line. A UsageError or
    ValueError from it is reported as a usage error (exit status 2)."""
    parser = argparse.ArgumentParser(prog=f"python -m {module}", description=description)
    add_arguments(parser)
    parser.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="simulated seconds per wall-clock second (default 1: real time)",
    )
    parser.add_argument("--seed", type=int, default=None, help="random seed")
    args = parser.parse_args(argv)
    try:
        emulator, hint = build(args)
    except (UsageError, ValueError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    return serve(emulator, hint)
