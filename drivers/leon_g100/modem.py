"""Bring-up and supervision of the LEON-G100 as a state machine.

    SYNC -> CONFIG -> SIM -> REGISTERING -> ATTACHING -> PDP_SETUP -> ACTIVATING -> ONLINE
                 ^                                                                  |
                 +---- BACKOFF (capped exponential, jitter) <--- failure / link lost +
                 +---- RESETTING (AT+CFUN=16) after `reset_after_failures` failures

ONLINE is supervised: every `poll_s` the signal (AT+CSQ), registration (AT+CREG?) and PDP
state (AT+UPSND=0,8) are read; the +UUPSDD URC (network dropped the context) and a +CREG URC
with a non-registered state end ONLINE at once. A dropped context is re-activated without
backoff (it is routine on GPRS); a failed bring-up counts as a failure and backs off.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

from gyrogate.backoff import Backoff
from gyrogate.drivers.leon_g100 import at
from gyrogate.drivers.leon_g100.engine import AtEngine, AtError
from gyrogate.drivers.leon_g100.sockets import ModemSockets
from gyrogate.errors import GyrogateError
from gyrogate.log import get_logger

log = get_logger(__name__)


class ModemState(Enum):
    STOPPED = "stopped"
    SYNC = "sync"
    CONFIG = "config"
    SIM = "sim"
    REGISTERING = "registering"
    ATTACHING = "attaching"
    PDP_SETUP = "pdp_setup"
    ACTIVATING = "activating"
    ONLINE = "online"
    BACKOFF = "backoff"
    RESETTING = "resetting"


class LinkLost(GyrogateError):
    """The modem lost registration or its PDP context while online."""

    def __init__(self, reason: str, pdp_only: bool = False) -> None:
        super().__init__(reason)
        self.pdp_only = pdp_only


@dataclass(frozen=True)
class ModemConfig:
    """What the supervisor needs (uplink.settings.ModemSettings maps onto it).

    apn, user, password: PDP profile; validated by at.quoted, never spliced raw.
    registration_timeout_s: wait for home or roaming registration (s).
    poll_s: supervision period while online (s).
    backoff_initial_s, backoff_max_s: retry delay after the first failure and its cap (s);
        each failure doubles it, and the delay is drawn uniformly in [d/2, d] (jitter).
    reset_after_failures: consecutive failures before AT+CFUN=16.
    reset_boot_s: wait after AT+CFUN=16 before talking to the modem again (s).
    sync_attempts: AT probes before the modem counts as not answering.
    """

    apn: str = "internet"
    user: str = ""
    password: str = ""
    registration_timeout_s: float = 120.0
    poll_s: float = 15.0
    backoff_initial_s: float = 2.0
    backoff_max_s: float = 120.0
    reset_after_failures: int = 4
    reset_boot_s: float = 10.0
    sync_attempts: int = 5
    sync_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        at.cmd_set_apn(self.apn)
        if self.user:
            at.cmd_set_user(self.user)
        if self.password:
            at.cmd_set_password(self.password)


class Modem:
    """Keeps the modem online; `online` is set while sockets can be opened."""

    def __init__(
        self, engine: AtEngine, sockets: ModemSockets, config: ModemConfig | None = None
    ) -> None:
        self.engine = engine
        self.sockets = sockets
        self.config = config or ModemConfig()
        self.state = ModemState.STOPPED
        self.state_since_s = time.time()
        self.online = asyncio.Event()
        self.rssi_dbm: int | None = None
        self.registration: int | None = None
        self.ip: str | None = None
        self.failures = 0
        self.resets = 0
        self.pdp_drops = 0
        self.registrations_lost = 0
        self.bring_ups = 0
        self.last_error: str | None = None
        self.activated_pdp = False  # the last bring-up activated the context
        self._lost: asyncio.Future[LinkLost] | None = None
        self._coverage = asyncio.Event()  # a +CREG URC said registered: cut a backoff short
        self._on_online: list[Callable[[], None]] = []
        engine.on_urc(self._on_urc)

    # --- status --------------------------------------------------------------------------

    def _set(self, state: ModemState) -> None:
        if state is not self.state:
            log.info("leon.state", state=state.value, previous=self.state.value)
            self.state = state
            self.state_since_s = time.time()

    def status(self) -> dict[str, Any]:
        return {
            "state": self.state.value,
            "state_since_s": round(self.state_since_s, 3),
            "rssi_dbm": self.rssi_dbm,
            "registration": self.registration,
            "ip": self.ip,
            "failures": self.failures,
            "resets": self.resets,
            "pdp_drops": self.pdp_drops,
            "registrations_lost": self.registrations_lost,
            "bring_ups": self.bring_ups,
            "last_error": self.last_error,
            "engine": self.engine.status(),
            "sockets": self.sockets.status(),
        }

    def on_online(self, callback: Callable[[], None]) -> None:
        """Call callback() (in the event loop) each time the modem comes online."""
        self._on_online.append(callback)

    async def wait_online(self, timeout_s: float | None = None) -> bool:
        try:
            async with asyncio.timeout(timeout_s):
                await self.online.wait()
        except TimeoutError:
            return False
        return True

    # --- the supervisor ------------------------------------------------------------------

    async def bring_up_once(self) -> bool:
        """One bring-up as run() does it, without supervision nor retries (`gyrogate check`):
        AtError at the step that failed, `state` naming it (SYNC: no answer, SIM,
        REGISTERING with `registration`, ATTACHING .. ACTIVATING: the data context). True
        when this call activated the PDP context (the caller may release it)."""
        self.activated_pdp = False
        await self._bring_up()
        return self.activated_pdp

    async def run(self) -> None:
        """Bring the modem up and keep it up until cancelled."""
        backoff = Backoff(self.config.backoff_initial_s, self.config.backoff_max_s)
        try:
            while True:
                try:
                    await self._bring_up()
                    self.failures = 0
                    backoff.reset()
                    await self._supervise()
                except LinkLost as lost:
                    self._go_offline(str(lost))
                    if lost.pdp_only:
                        continue
                except (AtError, ValueError, TimeoutError) as exc:
                    self._go_offline(str(exc))
                    self.failures += 1
                    if self.failures >= self.config.reset_after_failures:
                        await self._reset()
                        self.failures = 0
                        continue
                    self._set(ModemState.BACKOFF)
                    delay = backoff.next_delay_s()
                    log.info("leon.backoff", delay_s=round(delay, 2), failures=self.failures)
                    self._coverage.clear()
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(delay):
                            await self._coverage.wait()
        finally:
            self._go_offline("stopped")
            self._set(ModemState.STOPPED)

    def _go_offline(self, reason: str) -> None:
        if self.online.is_set():
            log.warning("leon.offline", reason=reason)
        self.online.clear()
        self.ip = None
        self.last_error = reason
        self.sockets.invalidate_all(reason)

    async def _reset(self) -> None:
        self._set(ModemState.RESETTING)
        self.resets += 1
        log.warning("leon.reset", resets=self.resets)
        with contextlib.suppress(AtError):
            await self.engine.command("AT+CFUN=16", timeout_s=5.0)
        await asyncio.sleep(self.config.reset_boot_s)

    async def _sync(self) -> None:
        self._set(ModemState.SYNC)
        for _ in range(self.config.sync_attempts):
            try:
                await self.engine.command("AT", timeout_s=self.config.sync_timeout_s)
                return
            except AtError:
                continue
        raise AtError("AT", "modem does not answer")

    async def _bring_up(self) -> None:
        c, cmd = self.config, self.engine.command
        loop = asyncio.get_running_loop()
        self._lost = loop.create_future()
        self.bring_ups += 1
        await self._sync()
        self._set(ModemState.CONFIG)
        await cmd("ATE0")
        await cmd("AT+CMEE=2")
        self._set(ModemState.SIM)
        if "READY" not in (await cmd("AT+CPIN?")).info("+CPIN:"):
            raise AtError("AT+CPIN?", "SIM not ready")
        self._set(ModemState.REGISTERING)
        await cmd("AT+CREG=1")
        deadline = loop.time() + c.registration_timeout_s
        while True:
            reg = at.parse_creg((await cmd("AT+CREG?")).info("+CREG:"))
            self.registration = reg.stat
            if reg.registered:
                break
            if reg.stat == 3:
                raise AtError("AT+CREG?", "registration denied")
            if loop.time() > deadline:
                raise AtError("AT+CREG?", f"not registered after {c.registration_timeout_s:g} s")
            await asyncio.sleep(min(1.0, c.poll_s))
        await self._poll_signal()
        self._set(ModemState.ATTACHING)
        if (await cmd("AT+CGATT?")).info("+CGATT:").split(":")[1].strip() != "1":
            await cmd("AT+CGATT=1")
        self._set(ModemState.PDP_SETUP)
        await cmd(at.cmd_set_apn(c.apn))
        if c.user:
            await cmd(at.cmd_set_user(c.user))
        if c.password:
            await cmd(at.cmd_set_password(c.password))
        await cmd(at.cmd_pdp_auth(3 if c.user else 0))
        await cmd(at.cmd_pdp_dynamic_ip())
        self._set(ModemState.ACTIVATING)
        if not await self._pdp_active():
            await cmd(at.cmd_pdp_activate())
            self.activated_pdp = True
        _, _, ip = at.parse_upsnd((await cmd(at.cmd_pdp_query(0))).info("+UPSND:"))
        self.ip = ip
        if self._lost.done():
            raise self._lost.result()
        self._set(ModemState.ONLINE)
        self.online.set()
        for callback in self._on_online:
            try:
                callback()
            except Exception:
                # Broad on purpose: a callback is the caller's code (the publisher's kick);
                # its bug must not take the link down. Logged with its traceback.
                log.exception("leon.on_online_failed")
        log.info("leon.online", ip=ip, rssi_dbm=self.rssi_dbm, registration=self.registration)

    async def _pdp_active(self) -> bool:
        response = await self.engine.command(at.cmd_pdp_query(8))
        _, _, value = at.parse_upsnd(response.info("+UPSND:"))
        return value == "1"

    async def _poll_signal(self) -> None:
        with contextlib.suppress(ValueError):
            self.rssi_dbm, _ = at.parse_csq((await self.engine.command("AT+CSQ")).info("+CSQ:"))

    async def _supervise(self) -> None:
        assert self._lost is not None
        while True:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.config.poll_s):
                    lost = await asyncio.shield(self._lost)
                raise lost
            await self._poll_signal()
            reg = at.parse_creg((await self.engine.command("AT+CREG?")).info("+CREG:"))
            self.registration = reg.stat
            if not reg.registered:
                self.registrations_lost += 1
                raise LinkLost(f"registration lost (stat {reg.stat})")
            if not await self._pdp_active():
                self.pdp_drops += 1
                raise LinkLost("PDP context not active", pdp_only=True)

    def _on_urc(self, text: str) -> None:
        lost: LinkLost | None = None
        if text.startswith("+UUPSDD:"):
            self.pdp_drops += 1
            lost = LinkLost("PDP context dropped by the network (+UUPSDD)", pdp_only=True)
        elif text.startswith("+CREG:"):
            with contextlib.suppress(ValueError):
                reg = at.parse_creg(text)
                self.registration = reg.stat
                if reg.registered:
                    self._coverage.set()
                if not reg.registered and self.online.is_set():
                    self.registrations_lost += 1
                    lost = LinkLost(f"registration lost (+CREG: {reg.stat})")
        if lost is not None:
            if self.online.is_set():
                self._go_offline(str(lost))
            if self._lost is not None and not self._lost.done():
                self._lost.set_result(lost)
