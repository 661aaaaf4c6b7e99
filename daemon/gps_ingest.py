"""GPS ingest: the LEA-6S's fixes into status, storage, gpsd and the estimator.

The receiver is read on the event loop (GpsReceiver.fixes). No fix for `gps_silence_s`
marks the GPS silent (logged once); a port that fails is closed and reopened with backoff.
Only the port's read is under the port's error handling: an error in what a fix goes on to
is the estimator's (EstimatorRunner.on_fix) or the store's, reported as such, and the GPS
goes on being read.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

from gyrogate.backoff import Backoff
from gyrogate.daemon.health import GpsHealth
from gyrogate.daemon.stopping import StopStep
from gyrogate.drivers.gps import GpsReceiver
from gyrogate.drivers.gps.receiver import GpsConfigError, GpsTimeoutError
from gyrogate.log import get_logger
from gyrogate.records import GpsFix

if TYPE_CHECKING:
    from gyrogate.daemon.service import GatewayService
    from gyrogate.daemon.service_settings import ServiceSettings

log = get_logger("gyrogate.daemon")

GPS_OPEN_TIMEOUT_S = 5.0


class GpsIngest:
    name = "gps"
    essential = False

    def __init__(self, host: GatewayService) -> None:
        self.host = host
        self.health = GpsHealth()
        self.receiver: GpsReceiver | None = None

    async def _open(self) -> GpsReceiver:
        h = self.host
        dev = h.opened_devices
        gps = await h.io.run(
            GpsReceiver.open, dev.gps_port, dev.gps_baud, timeout_s=GPS_OPEN_TIMEOUT_S
        )
        rate = h.settings.gps.rate_hz
        if rate != 1.0:
            try:
                await h.io.run(gps.configure_rate, rate, timeout_s=GPS_OPEN_TIMEOUT_S)
            except (GpsConfigError, TimeoutError) as exc:
                log.warning("gps.rate_not_set", rate_hz=rate, error=str(exc))
        return gps

    async def run(self) -> None:
        h = self.host
        backoff = Backoff(0.2, 5.0)
        while not h.stopping:
            if self.receiver is None:
                try:
                    self.receiver = await self._open()
                    backoff.reset()
                except (OSError, GpsConfigError, TimeoutError) as exc:
                    self.health.last_error = str(exc)
                    self.health.silent(f"cannot open {h.opened_devices.gps_port}: {exc}")
                    if await h.sleep(backoff.next_delay_s()):
                        return
                    continue
            fixes = self.receiver.fixes(timeout_s=self._silence_wall_s())
            try:
                while True:
                    try:
                        fix = await anext(fixes)
                    except GpsTimeoutError:
                        self.health.silent(f"no fix for {h.settings.daemon.gps_silence_s:g} s")
                        break
                    except OSError as exc:  # the port failed (unplugged adapter): reopen it
                        self._port_failed(exc)
                        if await h.sleep(backoff.next_delay_s()):
                            return
                        break
                    self.on_fix(fix)
                    if h.stopping:
                        # Python 3.11's wait_for inside the receiver can swallow this task's
                        # cancellation; with fixes still coming the stop would wait forever.
                        return
            finally:
                await fixes.aclose()

    def _port_failed(self, exc: BaseException) -> None:
        self.health.reopens += 1
        self.health.silent(f"GPS port failed: {exc}")
        self.host.error(f"gps: {exc}")
        self.close()

    def close(self) -> None:
        receiver, self.receiver = self.receiver, None
        if receiver is None:
            return
        try:
            receiver.close()
        except OSError as exc:  # pyserial's SerialException is an OSError
            log.debug("gps.close_failed", error=str(exc))

    def _silence_wall_s(self) -> float:
        # gps_silence_s is sensor time; at least 1 s of wall time, because at --speed 20
        # 3 s of sensor time is 0.15 s, less than a loaded host can hold a thread up.
        h = self.host
        return max(1.0, h.settings.daemon.gps_silence_s / h.opened_devices.time_scale)

    def on_fix(self, fix: GpsFix) -> None:
        h = self.host
        self.health.fix(
            fix.valid,
            {
                "t_unix_s": fix.t_unix_s,
                "lat_deg": fix.lat_deg,
                "lon_deg": fix.lon_deg,
                "speed_mps": fix.speed_mps,
                "course_deg": fix.course_deg,
                "num_sats": fix.num_sats,
                "hdop": fix.hdop,
            },
        )
        h.writer.store_fix(fix)
        if h.gpsd is not None:
            # The receiver's sky completes the TPV (DOPs, geoid separation) and goes as SKY.
            h.gpsd.publish(fix=fix, sky=getattr(self.receiver, "sky", None))
        self.health.late_fixes += h.estimation.on_fix(fix)
        h.events.on_fix(fix)

    def _receiver_counts(self) -> dict[str, int] | None:
        """The open receiver's input counters (bad checksums, unsolicited ACKs, ...) since it
        was opened: what the UART delivered that the driver had to throw away."""
        if self.receiver is None:
            return None
        counts = dataclasses.asdict(self.receiver.stats)
        return {k: v for k, v in counts.items() if isinstance(v, int)}

    def status(self) -> dict[str, Any]:
        return {"gps": {**self.health.as_dict(), "receiver": self._receiver_counts()}}

    def stop_steps(self) -> list[StopStep]:
        # The port's read does not see the stop: the task is cancelled once the sensor halted.
        return [
            StopStep("halt", self._cancel, timeout_s=0.0),
            StopStep("close", self._close_at_stop, timeout_s=0.0),
        ]

    async def _cancel(self, _budget_s: float) -> None:
        if self.host.supervisor is not None:
            await self.host.supervisor.cancel(self.name)

    async def _close_at_stop(self, _budget_s: float) -> None:
        self.close()

    def apply(self, settings: ServiceSettings) -> bool:
        return settings.gps != self.host.settings.gps
