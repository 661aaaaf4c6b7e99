"""The sensor's full rate for the post-trigger part of a crash window.

The event data recorder asks for 819.2 Hz at a trigger and releases it when the capture
ends (`EdrRecorder.request_rate`). `CaptureRate` carries that out in order, one change
after the other, so a release never overtakes its request:

- a sensor configured to sample slower (`imu.sample_rate_hz`) is set to sample at the
  asked rate first (SMPL_PRD, the rest of its configuration kept) and set back after;
  a failed setting back is retried with backoff, and once more at the stop, so the part
  is not left sampling faster than the database's configuration says;
- the acquisition thread polls at the asked rate, then at `imu.rate_hz` again.

Every configuration of the sensor (the probe, a re-probe's `ensure_configured`, these)
holds the same lock: two of them interleaved on the bus could leave either setting.
"""

from __future__ import annotations

import asyncio
import time
from typing import TYPE_CHECKING

from gyrogate.backoff import Backoff
from gyrogate.drivers.adis16405 import registers as r
from gyrogate.log import get_logger

if TYPE_CHECKING:
    from gyrogate.daemon.acquisition import AcquisitionThread
    from gyrogate.daemon.service import GatewayService

log = get_logger("gyrogate.daemon")

CONFIGURE_TIMEOUT_S = 5.0
RESTORE_ATTEMPTS = 5


class CaptureRate:
    """host: for the devices, the io threads and the settings. acq: the running
    acquisition. config_lock: held by every configuration of the sensor. sample_rate_hz:
    what the sensor was configured to sample at."""

    def __init__(
        self,
        host: GatewayService,
        acq: AcquisitionThread,
        config_lock: asyncio.Lock,
        sample_rate_hz: float,
    ) -> None:
        self.host = host
        self.acq = acq
        self.config_lock = config_lock
        self.sample_rate_hz = sample_rate_hz
        self.raised = False  # SMPL_PRD set faster than configured, not yet set back
        self.failures = 0
        self._last: asyncio.Task[None] | None = None

    def request(self, rate_hz: float | None) -> None:
        """Poll at rate_hz, at most the sensor's 819.2 Hz (None: back to imu.rate_hz).
        Nothing to do when the sensor's DIO1 paces the polls (data-ready mode keeps its
        configured rate) or when rate_hz is no faster than imu.rate_hz."""
        if self.acq.data_ready:
            return
        if rate_hz is not None:
            rate_hz = min(rate_hz, r.MAX_SAMPLE_RATE_HZ)
            if rate_hz <= self.acq.base_rate_hz:
                return
        before = self._last
        self._last = asyncio.get_running_loop().create_task(
            self._change(rate_hz, before), name="capture-rate"
        )

    async def _change(self, rate_hz: float | None, before: asyncio.Task[None] | None) -> None:
        if before is not None:
            await asyncio.wait([before])
        acq = self.acq
        if rate_hz is None:
            acq.request_rate(None)
            await self._set_back()
            return
        poll_hz = rate_hz
        if self.sample_rate_hz < rate_hz:
            got = await self._set_sample_rate(rate_hz)
            self.raised = True  # even when it failed: the part may have taken part of it
            poll_hz = min(rate_hz, got if got is not None else self.sample_rate_hz)
        if poll_hz > acq.base_rate_hz:
            acq.request_rate(poll_hz)

    async def _set_back(self) -> None:
        backoff = Backoff(0.2, 2.0)
        for _ in range(RESTORE_ATTEMPTS):
            if not self.raised:
                return
            if await self._set_sample_rate(self.sample_rate_hz) is not None:
                self.raised = False
                return
            if await self.host.sleep(backoff.next_delay_s()):
                return  # stopping: restore() at the stop tries once more

    async def restore(self, budget_s: float) -> None:
        """At the stop, after the acquisition ended: the changes under way finish, and a
        sensor still set faster is set back, within budget_s."""
        t_end = time.monotonic() + budget_s
        if self._last is not None and not self._last.done():
            await asyncio.wait([self._last], timeout=max(0.0, t_end - time.monotonic()))
            self._last.cancel()
        if self.raised and t_end - time.monotonic() > 0.1:
            timeout_s = t_end - time.monotonic()
            if await self._set_sample_rate(self.sample_rate_hz, timeout_s) is not None:
                self.raised = False
        if self.raised:
            log.error(
                "sensor.sample_rate_left_raised",
                configured_hz=self.sample_rate_hz,
                note="the next start configures it again",
            )

    async def _set_sample_rate(
        self, rate_hz: float, timeout_s: float = CONFIGURE_TIMEOUT_S
    ) -> float | None:
        """The sensor's sample rate (SMPL_PRD), the rest of its configuration kept; what it
        now samples at, or None when the change failed (counted, logged)."""
        h = self.host
        imu_s = h.settings.imu
        imu = h.opened_devices.imu
        try:
            async with self.config_lock:
                cfg = await h.io.run(
                    imu.configure,
                    rate_hz,
                    imu_s.filter_taps,
                    imu_s.gyro_range_dps,
                    timeout_s=timeout_s,
                )
        except (OSError, RuntimeError, TimeoutError) as exc:
            self.failures += 1
            log.warning("sensor.sample_rate_not_set", rate_hz=rate_hz, error=str(exc))
            return None
        log.info("sensor.sample_rate", sample_rate_hz=round(cfg.sample_rate_hz, 2))
        return cfg.sample_rate_hz
