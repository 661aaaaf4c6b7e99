"""The sensor supervisor: the ADIS16405 from probe to blocks, and its health.

run() probes, self-tests and configures the sensor (retried with backoff: an absent sensor
delays READY=1, it never ends the daemon), builds the estimator, starts the acquisition
thread and then takes each 40-frame block: health check, storage, estimator. A block with
no readable frame marks the sensor lost and starts the re-probe (capped exponential
backoff); an EA flag triggers a DIAG_STAT read, at most once a second.

While the event data recorder captures the part of a window after a crash, it asks for the
sensor's full 819.2 Hz (`request_rate`): the sensor is set to sample at it if configured
slower, the acquisition polls at it, the driving events and the recorder take those blocks,
and everything else (health, database, estimator) the configured-rate blocks `NominalRate`
keeps of them.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Coroutine
from typing import TYPE_CHECKING, Any

from gyrogate.backoff import Backoff
from gyrogate.daemon.acquisition import AcquisitionFailed, AcquisitionThread, RawBlock
from gyrogate.daemon.capture_rate import CaptureRate
from gyrogate.daemon.health import SensorHealth, check_block
from gyrogate.daemon.nominal_rate import NominalRate
from gyrogate.daemon.settings import needs_realtime_restart, restart_needed
from gyrogate.daemon.stopping import StopStep
from gyrogate.daemon.supervisor import until_end
from gyrogate.log import get_logger
from gyrogate.records import ImuSeries
from gyrogate.storage import ImuConfig
from gyrogate.storage.recording import frames_to_imu

if TYPE_CHECKING:
    from gyrogate.daemon.service import GatewayService
    from gyrogate.daemon.service_settings import ServiceSettings
    from gyrogate.drivers.adis16405.mounting import Mounting

log = get_logger("gyrogate.daemon")

PROBE_TIMEOUT_S = 5.0
REPROBE_TIMEOUT_S = 3.0
DIAG_TIMEOUT_S = 2.0
DIAG_INTERVAL_S = 1.0
# The polls status.json's jitter percentiles cover (the acquisition's default window).
STATUS_LATENESS_POLLS = 4096


class SensorSupervisor:
    name = "sensor"
    essential = True

    def __init__(self, host: GatewayService, lateness_window: int) -> None:
        self.host = host
        self.health = SensorHealth()
        self.acq: AcquisitionThread | None = None
        self.blocks: asyncio.Queue[RawBlock | AcquisitionFailed | None] = asyncio.Queue()
        self.ready = False
        self.sensor_t0 = math.nan
        self.last_block_mono = time.monotonic()
        self.blocks_seen = 0
        self.nominal: NominalRate | None = None
        # the gyro range and mounting the estimator and the driving events decode with
        self._decode_as: tuple[int, Mounting] | None = None
        self._lateness_window = lateness_window
        self._last_diag_mono = -math.inf
        self._rate_window: deque[tuple[float, int]] = deque(maxlen=16)
        self._children: set[asyncio.Task[None]] = set()
        self._reprobe: asyncio.Task[None] | None = None
        # held by every configuration of the sensor (probe, re-probe, capture rate)
        self._config_lock = asyncio.Lock()
        self.capture_rate: CaptureRate | None = None

    # -- start ----------------------------------------------------------------------

    async def run(self) -> None:
        if self.acq is None:
            await self._start()
            if self.acq is None:  # stopped before the sensor answered
                return
        await self._take_blocks()

    async def _start(self) -> None:
        h = self.host
        s = h.settings
        dev = h.opened_devices
        await self._probe_until_ok()
        if h.stopping:
            return
        imu = dev.imu
        cfg = ImuConfig(
            s.imu.rate_hz,
            imu.config.sample_rate_hz,
            imu.config.gyro_range_dps,
            imu.config.filter_taps,
            _three(imu.mounting.axes()),
        )
        await h.in_storage(h.opened_store.set_config, cfg)
        self.nominal = NominalRate(s.imu.rate_hz)
        await h.estimation.build(dev.context, imu)
        h.events.build(imu)
        self._decode_as = (imu.config.gyro_range_dps, imu.mounting)  # as both were built
        loop = asyncio.get_running_loop()
        blocks = self.blocks

        def hand_on(block: RawBlock) -> None:
            # Called in the acquisition thread: only hand the block to the loop.
            with contextlib.suppress(RuntimeError):  # the loop is already closed
                loop.call_soon_threadsafe(blocks.put_nowait, block)

        def failed(exc: BaseException) -> None:
            # Called in the acquisition thread as it ends on a defect: behind its last block.
            end = AcquisitionFailed(f"acquisition thread ended: {type(exc).__name__}: {exc}")
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(blocks.put_nowait, end)

        acq = AcquisitionThread(
            imu.read_burst_into,
            hand_on,
            rate_hz=s.imu.rate_hz,
            realtime_priority=s.daemon.realtime_priority or None,
            time_origin=dev.time_origin,
            wait_for_sample=dev.wait_for_sample,
            lateness_window=self._lateness_window,
            on_failure=failed,
        )
        # Everything built so far (modules, SQLAlchemy, the estimator) lives as long as the
        # process: moved out of the collector's reach, a full collection no longer walks it
        # while holding the GIL the acquisition thread is waiting for.
        gc.collect()
        gc.freeze()
        self.sensor_t0 = dev.now_s()
        acq.start()
        self.acq = acq
        self.capture_rate = CaptureRate(h, acq, self._config_lock, imu.config.sample_rate_hz)
        self.ready = True
        h.notifier.ready(f"recording at {s.imu.rate_hz:g} Hz")
        log.info(
            "daemon.ready",
            rate_hz=s.imu.rate_hz,
            method=s.estimator.method,
            sample_rate_hz=round(imu.config.sample_rate_hz, 2),
            gyro_range_dps=imu.config.gyro_range_dps,
            next_block_seq=h.opened_store.next_block_seq,
        )

    async def _probe_until_ok(self) -> None:
        """PROD_ID, self-test and configuration; retried with backoff until they pass."""
        h = self.host
        imu_s = h.settings.imu
        imu = h.opened_devices.imu
        backoff = Backoff(0.2, h.settings.daemon.reprobe_max_s)
        t_first = time.monotonic()
        while not h.stopping:
            try:
                async with self._config_lock:
                    await h.io.run(imu.probe, 1.0, timeout_s=PROBE_TIMEOUT_S)
                    test = await h.io.run(imu.self_test, timeout_s=PROBE_TIMEOUT_S)
                    if not test.passed:
                        h.error(f"sensor self-test failed: {test.diag}")
                        log.warning("sensor.self_test_failed", diag=str(test.diag))
                    await h.io.run(
                        imu.configure,
                        imu_s.sample_rate_hz,
                        imu_s.filter_taps,
                        imu_s.gyro_range_dps,
                        timeout_s=PROBE_TIMEOUT_S,
                    )
                if self.health.state == "lost":
                    self.health.recovered(True, time.monotonic() - t_first)
                return
            except (OSError, RuntimeError, TimeoutError) as exc:
                self.health.reprobes += 1
                if self.health.state != "lost":
                    self.health.state = "lost"
                    h.error(f"sensor probe failed: {exc}")
                    log.warning("sensor.probe_failed", error=str(exc), note="retrying")
                h.notifier.status(f"waiting for the IMU: {exc}")
            await h.sleep(backoff.next_delay_s())

    def stop_steps(self) -> list[StopStep]:
        # An absent sensor is still being probed: a probe call may take its full timeout.
        return [
            StopStep("halt", self._cancel_probe, timeout_s=6.0, keep_s=5.0),
            StopStep("halt", self.stop, timeout_s=3.0, keep_s=4.0),
        ]

    async def _cancel_probe(self, budget_s: float) -> None:
        if self.acq is None and self.host.supervisor is not None:
            await self.host.supervisor.cancel(self.name, budget_s)

    async def stop(self, budget_s: float) -> None:
        """The acquisition stops (its partial block handed on), then the end of the blocks;
        a sensor set faster for a capture is set back in what is left of budget_s."""
        h = self.host
        t_end = time.monotonic() + budget_s
        if self.acq is not None:
            try:
                await h.io.run(self.acq.stop, 2.0, timeout_s=budget_s)
            except TimeoutError:
                log.warning("daemon.acquisition_stop_timeout", note="stopping without it")
        # Behind the partial block (call_soon_threadsafe keeps the order).
        asyncio.get_running_loop().call_soon(self.blocks.put_nowait, None)
        for task in list(self._children):
            task.cancel()
        if self.capture_rate is not None:
            await self.capture_rate.restore(max(0.0, t_end - time.monotonic() - 0.05))

    # -- blocks ---------------------------------------------------------------------

    async def _take_blocks(self) -> None:
        h = self.host
        taken: AsyncIterator[RawBlock | AcquisitionFailed] = until_end(
            self.blocks, lambda: h.stopping and self.acq is None, 1.0
        )
        async for block in taken:
            if isinstance(block, AcquisitionFailed):
                # No more samples will come: the component fails, and the supervisor's rule
                # starts it again (probe, a new thread) after its backoff.
                self.acq = None
                raise block
            try:
                self._on_block(block)
            except Exception as exc:  # one bad block must not end the recording
                h.error(f"block {block.index}: {exc}")
                log.exception("daemon.block_failed", block=block.index)
        if self.nominal is not None:
            for nominal in self.nominal.flush():
                self._on_nominal_block(nominal)
        # behind the last block's records: the storage writer's end
        h.writer.records.put_nowait(None)

    def _on_block(self, block: RawBlock) -> None:
        self.last_block_mono = time.monotonic()
        self.blocks_seen += 1
        decoded = self._decode(block)
        assert self.nominal is not None, "blocks come only once the sensor is configured"
        for nominal in self.nominal.blocks(block):
            # a block read at the configured rate passes NominalRate as the same object
            self._on_nominal_block(nominal, decoded if nominal is block else None)
        # the recorder and the detector take every poll, at whatever rate it was read
        self.host.events.on_block(block, decoded)

    def _decode(self, block: RawBlock) -> tuple[ImuSeries, int] | None:
        """The block's samples, decoded once for the driving events and the estimator (the
        decode is a fair share of the work of a block); None when it does not decode, and
        each then meets the block's fault itself, as it would alone."""
        if self._decode_as is None:
            return None
        gyro_range_dps, mounting = self._decode_as
        try:
            return frames_to_imu(block.words, block.t_unix_s, gyro_range_dps, mounting)
        except (ValueError, TypeError, IndexError):
            return None

    def _on_nominal_block(
        self, block: RawBlock, decoded: tuple[ImuSeries, int] | None = None
    ) -> None:
        h = self.host
        check = check_block(block.words)
        if self.health.observe(check, block.index) == "lost":
            h.error(self.health.last_error or "sensor lost")
            if self._reprobe is None or self._reprobe.done():
                self._reprobe = self._child(self._reprobe_until_back(), "reprobe")
        if check.alarm and time.monotonic() - self._last_diag_mono > DIAG_INTERVAL_S:
            self._last_diag_mono = time.monotonic()
            self._child(self._read_diag(), "diag")
        if check.unreadable < check.frames:
            h.writer.store_block(block)
        for rec in h.estimation.on_block(block.words, block.t_unix_s, decoded):
            h.writer.records.put_nowait(rec)

    def request_rate(self, rate_hz: float | None) -> None:
        """The recorder's request_rate (daemon/capture_rate.py); none taken once stopping
        (the stop sets a raised sensor back itself)."""
        if self.capture_rate is not None and not self.host.stopping:
            self.capture_rate.request(rate_hz)

    def _child(self, coro: Coroutine[Any, Any, None], name: str) -> asyncio.Task[None]:
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._children.add(task)
        task.add_done_callback(self._children.discard)
        return task

    async def _read_diag(self) -> None:
        try:
            diag = await self.host.io.run(
                self.host.opened_devices.imu.read_diag, timeout_s=DIAG_TIMEOUT_S
            )
        except (OSError, RuntimeError, TimeoutError) as exc:
            log.debug("sensor.diag_unreadable", error=str(exc))
            return
        self.health.diag(list(diag.flags))

    async def _reprobe_until_back(self) -> None:
        h = self.host
        backoff = Backoff(0.1, h.settings.daemon.reprobe_max_s)
        t_lost = time.monotonic()
        imu = h.opened_devices.imu
        while not await h.sleep(backoff.next_delay_s()):
            self.health.reprobes += 1
            try:
                async with self._config_lock:
                    changed = await h.io.run(imu.ensure_configured, timeout_s=REPROBE_TIMEOUT_S)
            except (OSError, RuntimeError, TimeoutError) as exc:
                self.health.detail = f"re-probe {self.health.reprobes}: {exc}"
                continue
            self.health.recovered(changed, time.monotonic() - t_lost)
            return

    # -- status ---------------------------------------------------------------------

    def sensor_time_s(self) -> float:
        dev = self.host.devices
        return dev.now_s() - self.sensor_t0 if dev is not None and self.ready else 0.0

    def acquisition_status(self) -> dict[str, Any]:
        a: dict[str, Any] = {"target_rate_hz": self.host.settings.imu.rate_hz}
        acq = self.acq
        if acq is None:
            return a
        now = time.monotonic()
        st = acq.stats
        self._rate_window.append((now, st.polls))
        t_old, n_old = self._rate_window[0]
        rate = (st.polls - n_old) / (now - t_old) if now > t_old else math.nan
        p50, p99 = st.lateness.percentiles_ms(50, 99, last=STATUS_LATENESS_POLLS)
        a.update(
            rate_hz=rate,
            poll_rate_hz=acq.rate_hz,
            rate_switches=st.rate_switches,
            rate_change_failures=self.capture_rate.failures if self.capture_rate else 0,
            sensor_sample_rate_hz=self._sensor_sample_rate_hz(),
            polls=st.polls,
            missed=st.missed,
            missed_fraction=st.missed / max(1, st.polls + st.missed),
            late=st.late,
            repeated=st.repeated,
            blocks=st.blocks,
            jitter_p50_ms=p50,
            jitter_p99_ms=p99,
            realtime=st.realtime,
            data_ready=acq.data_ready,
            ready_timeouts=st.ready_timeouts,
            read_errors=st.read_errors,
            last_read_error=st.last_read_error,
            queue=self.blocks.qsize(),
        )
        return a

    def _sensor_sample_rate_hz(self) -> float | None:
        dev = self.host.devices
        return None if dev is None else round(dev.imu.config.sample_rate_hz, 3)

    def status(self) -> dict[str, Any]:
        return {
            "ready": self.ready,
            "sensor_time_s": self.sensor_time_s(),
            "acquisition": self.acquisition_status(),
            "sensor": self.health.as_dict(),
        }

    def apply(self, settings: ServiceSettings) -> bool:
        changed = restart_needed(self.host.settings, settings)
        return any(p.startswith("imu.") for p in changed) or needs_realtime_restart(changed)


def _three(axes: list[str]) -> tuple[str, str, str]:
    x, y, z = axes
    return x, y, z
