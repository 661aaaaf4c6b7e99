"""The acquisition thread: burst reads at absolute deadlines, handed on in 40-frame blocks.

It runs outside the event loop because a 240-819.2 Hz deadline loop cannot share a thread
with network and storage work. Per poll it sleeps to the deadline, does one burst transfer,
stores its bytes and time into preallocated buffers and counts the poll: nothing is
decoded, logged, locked (beyond the driver's bus lock) or allocated per poll. The words,
ND counts, lateness percentiles, read gaps and UTC times are worked out per block with
numpy; decoding, storage and estimation happen per block, elsewhere.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gyrogate.daemon.pacing import DeadlineTicker, LatenessStats
from gyrogate.drivers.adis16405 import codec
from gyrogate.drivers.adis16405 import registers as r
from gyrogate.errors import GyrogateError
from gyrogate.log import get_logger

_log = get_logger(__name__)
SWITCH_INTERVAL_S = 0.00025
THREAD_NAME = "gyrogate-acq"
_GYRO_X_WORD = 1  # index of XGYRO_OUT in a burst: its ND flag stands for the whole burst


@dataclass(slots=True)
class RawBlock:
    """Consecutive polls: raw burst words (N, 12) uint16 and each poll's time.

    t_mono_s: the monotonic time of each transfer (s); t_unix_s: the same mapped to UTC
    through one (monotonic, wall) pair taken at start, so a wall-clock step mid-run does
    not bend the samples' spacing.
    """

    index: int
    words: np.ndarray
    t_mono_s: np.ndarray
    t_unix_s: np.ndarray
    missed: int  # deadlines skipped inside this block (host stalls)
    rate_hz: float  # the poll rate asked for the block (data-ready mode: the configured one)


class AcquisitionFailed(GyrogateError):
    """The acquisition thread ended on an error other than a refused transfer."""


@dataclass(slots=True)
class AcquisitionStats:
    polls: int = 0
    missed: int = 0  # deadlines skipped because the thread woke a whole period late
    late: int = 0  # polls that woke more than half a period after their deadline
    repeated: int = 0  # polls whose burst had ND clear: no new sensor sample since the last
    blocks: int = 0
    lateness: LatenessStats = field(default_factory=LatenessStats)
    realtime: bool = False
    ready_timeouts: int = 0  # data-ready mode: no DIO1 edge within two periods
    rate_switches: int = 0  # poll-rate changes made (request_rate)
    # Transfers the bus refused (OSError: EIO on a sensor unplugged, a driver reset): each
    # read as an unreadable frame, so the health check sees the sensor lost.
    read_errors: int = 0
    last_read_error: str | None = None
    # What ended the thread when something other than the bus failed (a defect): the loop is
    # told through on_failure and the sensor supervisor's restart rule takes it from there.
    failure: str | None = None
    # Time between two successive reads: what a host stall costs, in one number and as counts
    # over thresholds (computed per block from the read times, not per sample).
    longest_gap_s: float = 0.0
    gaps_over_10ms: int = 0
    gaps_over_50ms: int = 0
    gaps_over_100ms: int = 0
    last_read_s: float | None = None

    def add_read_times(self, t_mono_s: np.ndarray) -> None:
        if not len(t_mono_s):
            return
        gaps = np.diff(t_mono_s)
        longest = float(gaps.max()) if len(gaps) else 0.0
        n10 = int(np.count_nonzero(gaps > 0.010))
        n50 = int(np.count_nonzero(gaps > 0.050))
        n100 = int(np.count_nonzero(gaps > 0.100))
        if self.last_read_s is not None:
            first = float(t_mono_s[0]) - self.last_read_s
            longest = max(longest, first)
            n10 += first > 0.010
            n50 += first > 0.050
            n100 += first > 0.100
        self.longest_gap_s = max(self.longest_gap_s, longest)
        self.gaps_over_10ms += n10
        self.gaps_over_50ms += n50
        self.gaps_over_100ms += n100
        self.last_read_s = float(t_mono_s[-1])


class AcquisitionThread:
    """Polls `read_burst_into(block, row) -> t_mono_s` at `rate_hz` in a thread of its own.

    When `read_burst_into` is the method of a driver that also offers `raw_burst_reader()`
    (Adis16405 does), the loop uses that instead: each poll copies the transfer's bytes into
    a preallocated buffer, and the words are cut out of it per block. `on_block(RawBlock)` is
    called from the acquisition thread for every full block (and the partial one at stop); it
    must only hand the block on (e.g. loop.call_soon_threadsafe).

    `request_rate(rate_hz)` changes the poll rate from any thread (None: back to the rate it
    was made with). The block being read ends at the next poll, partial, so every block is
    read at one rate (`RawBlock.rate_hz`); the new deadlines start one new period after that
    poll. The check costs the loop nothing: the request sets the same event a stop does.
    """

    def __init__(
        self,
        read_burst_into: Callable[[np.ndarray, int], float],
        on_block: Callable[[RawBlock], None],
        *,
        rate_hz: float = 240.0,
        block_frames: int = 40,
        realtime_priority: int | None = 20,
        monotonic: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        time_origin: tuple[float, float] | None = None,
        wait_for_sample: Callable[[float], bool] | None = None,
        lateness_window: int = 4096,
        start_s: float | None = None,
        on_failure: Callable[[BaseException], None] | None = None,
    ) -> None:
        self.rate_hz = rate_hz  # the poll rate now
        self.base_rate_hz = rate_hz
        self._wanted_rate_hz = rate_hz
        # Deadlines are start_s + k / rate_hz on `monotonic` (default: when the thread starts);
        # two loops given the same start_s and rate sleep to the same instants (the benchmark's
        # bare loop beside the daemon's).
        self.start_s = start_s
        self.block_frames = block_frames
        self.realtime_priority = realtime_priority
        # lateness_window: polls kept for the lateness percentiles (a benchmark keeps a run).
        self.stats = AcquisitionStats(lateness=LatenessStats(lateness_window))
        self._read = read_burst_into
        make_raw = getattr(getattr(read_burst_into, "__self__", None), "raw_burst_reader", None)
        self._raw_read: Callable[[bytearray, int], float] | None = (
            make_raw() if make_raw is not None else None
        )
        self._on_block = on_block
        self._on_failure = on_failure
        self._monotonic = monotonic
        self._sleep = sleep
        self._stop = threading.Event()
        # set by a stop or by a rate request: the one flag the poll loop reads
        self._interrupt = threading.Event()
        self._thread: threading.Thread | None = None
        # (t on the read's clock, UTC Unix s) of one instant: the timestamps' mapping to UTC.
        # By default the pacing clock now and the wall clock now; a simulated device whose
        # clock is not the pacing clock passes its own pair.
        if time_origin is None:
            time_origin = (monotonic(), time.time())
        self._mono0, self._unix0 = time_origin
        # Data-ready mode: wait_for_sample(timeout_s) blocks until the sensor's DIO1 edge
        # (True) or the timeout (False) instead of sleeping to the next deadline.
        self._wait_for_sample = wait_for_sample

    @property
    def native_id(self) -> int | None:
        """The thread's kernel id (for per-thread CPU in /proc), once started."""
        return self._thread.native_id if self._thread is not None else None

    @property
    def data_ready(self) -> bool:
        """Paced by the sensor's data-ready line rather than by deadlines."""
        return self._wait_for_sample is not None

    def start(self) -> None:
        # A thread waking at its deadline waits for the GIL up to the switch interval
        # (5 ms by default: more than a period at 240 Hz). 0.25 ms keeps that wait a fraction
        # of the 1.22 ms period at 819.2 Hz; measured (bench realtime) it brings the daemon's
        # p95 lateness from ~1.5x to ~1.2x the bare loop's, for under 1 % more CPU.
        if sys.getswitchinterval() > SWITCH_INTERVAL_S:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._thread = threading.Thread(target=self._run, name=THREAD_NAME, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop after the current poll; the partial block is handed on before this returns."""
        self._stop.set()
        self._interrupt.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def request_rate(self, rate_hz: float | None) -> None:
        """Poll at rate_hz from the next poll on (None: the rate the thread was made with)."""
        wanted = self.base_rate_hz if rate_hz is None else float(rate_hz)
        if not wanted > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self._wanted_rate_hz = wanted
        self._interrupt.set()

    def __enter__(self) -> AcquisitionThread:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _enter_realtime(self) -> None:
        if self.realtime_priority is None:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
        except (PermissionError, OSError, AttributeError) as exc:
            _log.info("realtime_scheduling_unavailable", reason=str(exc), policy="SCHED_FIFO")
            return
        self.stats.realtime = True
        _log.info("realtime_scheduling", policy="SCHED_FIFO", priority=self.realtime_priority)

    def _run(self) -> None:
        try:
            self._poll()
        except Exception as exc:  # a defect here must not leave the daemon without samples
            self.stats.failure = f"{type(exc).__name__}: {exc}"
            _log.exception("acquisition.failed", error=self.stats.failure)
            if self._on_failure is not None:
                self._on_failure(exc)

    def _unreadable(self, buf: Any, row: int, raw: bool, exc: OSError) -> float:
        """A transfer the bus refused: the frame reads as all zeros (unreadable), counted;
        logged on the first of a run of them. Returns the poll's time."""
        st = self.stats
        if raw:
            size = codec.BURST_BYTES
            buf[row * size : (row + 1) * size] = bytes(size)
        else:
            buf[row] = 0
        st.read_errors += 1
        error = f"{type(exc).__name__}: {exc}"
        if st.last_read_error is None:
            _log.warning("acquisition.read_failed", error=error, read_errors=st.read_errors)
        st.last_read_error = error
        return self._monotonic()

    def _poll(self) -> None:
        """Per poll: sleep to the deadline, one transfer, two stores and a count. Everything
        else (words, ND, lateness, gaps, UTC times) is done per block in `_hand_on`."""
        self._enter_realtime()
        n = self.block_frames
        ticker = DeadlineTicker(
            self.rate_hz, clock=self._monotonic, sleep=self._sleep, start_s=self.start_s
        )
        self.start_s = ticker.start_s
        raw = self._raw_read is not None
        # bytes into a bytearray (raw) or words into an array: one call either way
        read: Callable[[Any, int], float] = (
            self._raw_read if self._raw_read is not None else self._read
        )
        interrupted = self._interrupt.is_set
        ready = self._wait_for_sample
        st = self.stats
        index = 0
        while True:
            sleep_to_next = ticker.sleep_to_next
            ready_timeout_s = 2.0 / self.rate_hz
            buf: Any = (
                bytearray(n * codec.BURST_BYTES) if raw else np.zeros((n, r.BURST_WORDS), np.uint16)
            )
            t_mono = np.zeros(n)
            lateness = np.zeros(n)
            missed_before = ticker.missed_total
            row = 0
            while row < n and not interrupted():
                if ready is None:
                    lateness[row] = sleep_to_next()
                elif not ready(ready_timeout_s):
                    # The sensor paces the loop (DIO1 at its sample rate); a missing edge is
                    # counted and the read goes ahead, so a dead line degrades to polling.
                    st.ready_timeouts += 1
                try:
                    t_mono[row] = read(buf, row)
                except OSError as exc:
                    t_mono[row] = self._unreadable(buf, row, raw, exc)
                else:
                    if st.last_read_error is not None:
                        _log.info("acquisition.read_recovered", read_errors=st.read_errors)
                        st.last_read_error = None
                st.polls += 1
                row += 1
            if row:
                words: np.ndarray = codec.burst_words_from_bytes(buf) if raw else buf
                missed = ticker.missed_total - missed_before
                self._hand_on(index, words[:row], t_mono[:row], lateness[:row], missed)
                index += 1
            if row < n:
                self._interrupt.clear()
                # stop() sets _stop before _interrupt: a stop is never lost to the clear
                if self._stop.is_set():
                    return
                ticker = self._switch_rate(ticker)

    def _switch_rate(self, ticker: DeadlineTicker) -> DeadlineTicker:
        """The rate asked by request_rate (one log line a switch)."""
        wanted = self._wanted_rate_hz
        if wanted == self.rate_hz:
            return ticker
        _log.info("acquisition.rate", rate_hz=wanted, was_hz=self.rate_hz)
        self.rate_hz = wanted
        self.stats.rate_switches += 1
        # the first deadline one new period after the poll just made, not at once: a read
        # straight after it would find the same sensor sample
        start_s = self._monotonic() + 1.0 / wanted
        return DeadlineTicker(wanted, clock=self._monotonic, sleep=self._sleep, start_s=start_s)

    def _hand_on(
        self,
        index: int,
        words: np.ndarray,
        t_mono: np.ndarray,
        lateness_s: np.ndarray,
        missed: int,
    ) -> None:
        st = self.stats
        st.blocks += 1
        st.missed += missed
        st.repeated += int(np.count_nonzero((words[:, _GYRO_X_WORD] & r.FLAG_ND) == 0))
        if self._wait_for_sample is None:
            st.lateness.add_many(lateness_s)
            st.late += int(np.count_nonzero(lateness_s > 0.5 / self.rate_hz))
        st.add_read_times(t_mono)
        t_unix = self._unix0 + (t_mono - self._mono0)
        self._on_block(RawBlock(index, words, t_mono, t_unix, missed, self.rate_hz))
