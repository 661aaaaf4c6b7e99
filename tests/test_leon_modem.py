"""The bring-up / supervision state machine against the emulator on a real pty."""

from __future__ import annotations

import asyncio
import time

import pytest
import serial

from gyrogate.drivers.leon_g100.at import UnsafeParameter
from gyrogate.drivers.leon_g100.engine import AtEngine
from gyrogate.drivers.leon_g100.modem import Modem, ModemConfig, ModemState
from gyrogate.drivers.leon_g100.sockets import ModemSockets
from gyrogate.sim.leon_g100 import LeonEmulator, LeonFault

FAST = {"rtt_min_s": 0.02, "rtt_max_s": 0.04, "boot_s": 0.3, "registration_s": 0.2}
CONFIG = ModemConfig(
    poll_s=0.3,
    backoff_initial_s=0.1,
    backoff_max_s=0.4,
    reset_after_failures=2,
    reset_boot_s=0.3,
    sync_attempts=2,
    sync_timeout_s=0.2,
    registration_timeout_s=1.0,
)


def run_modem(faults, body, config: ModemConfig = CONFIG, timeouts=None):
    async def main():
        with LeonEmulator(faults=faults, **FAST) as emu:
            port = serial.Serial(emu.port, 115200, timeout=0)
            engine = AtEngine(port, timeouts_s=timeouts or {"AT": 0.5})
            await engine.start()
            sockets = ModemSockets(engine)
            modem = Modem(engine, sockets, config)
            states: list[ModemState] = []
            original = modem._set

            def record(state):
                if not states or states[-1] is not state:
                    states.append(state)
                original(state)

            modem._set = record
            task = asyncio.create_task(modem.run())
            try:
                return await body(modem, emu, states)
            finally:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
                await engine.close()
                port.close()

    return asyncio.run(main())


async def until(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        await asyncio.sleep(0.02)
    return False


def test_bring_up_walks_every_state_to_online():
    async def body(modem, emu, states):
        assert await modem.wait_online(10)
        return modem.status(), list(states)

    status, states = run_modem([], body)
    assert (
        states[:9]
        == [
            ModemState.SYNC,
            ModemState.CONFIG,
            ModemState.SIM,
            ModemState.REGISTERING,
            ModemState.ATTACHING,
            ModemState.PDP_SETUP,
            ModemState.ACTIVATING,
            ModemState.ONLINE,
        ][: len(states[:9])]
    )
    assert status["state"] == "online"
    assert status["ip"].startswith("10.")
    assert status["rssi_dbm"] == -113 + 2 * 17
    assert status["registration"] == 1


def test_pdp_drop_is_reactivated_without_backoff():
    async def body(modem, emu, states):
        assert await modem.wait_online(10)
        emu.inject("pdp_dropped")
        assert await until(lambda: modem.pdp_drops >= 1, 5)
        assert await modem.wait_online(5)
        return modem.status(), list(states)

    status, states = run_modem([], body)
    assert status["pdp_drops"] >= 1
    assert ModemState.BACKOFF not in states
    assert status["failures"] == 0


def test_no_sim_backs_off_and_comes_online_when_the_sim_is_back():
    async def body(modem, emu, states):
        await until(lambda: modem.last_error is not None, 5)
        error = modem.last_error
        assert await modem.wait_online(15)
        return error, list(states)

    error, states = run_modem([LeonFault(0.0, "no_sim", 2.0)], body)
    assert "SIM" in error
    assert ModemState.BACKOFF in states
    assert states[-1] is ModemState.ONLINE


@pytest.mark.slow
def test_silent_modem_is_reset_after_repeated_failures():
    async def body(modem, emu, states):
        assert await modem.wait_online(10)
        emu.inject("no_reply", 3.0)
        assert await until(lambda: modem.resets >= 1, 10)
        assert await until(lambda: modem.online.is_set(), 15)
        return modem.status(), list(states)

    status, states = run_modem([], body)
    assert status["resets"] >= 1
    assert ModemState.RESETTING in states
    assert status["engine"]["timeouts"] >= 2


def test_modem_reset_by_itself_is_noticed_and_brought_back():
    async def body(modem, emu, states):
        assert await modem.wait_online(10)
        emu.inject("reset")
        assert await until(lambda: not modem.online.is_set(), 5)
        assert await modem.wait_online(15)
        return emu.stats.resets, modem.status()

    resets, status = run_modem([], body)
    assert resets == 1
    assert status["state"] == "online"


@pytest.mark.parametrize(
    "field,value",
    [("apn", 'internet";+CFUN=16'), ("user", "a\r\nAT"), ("password", "pä"), ("apn", "x" * 65)],
)
def test_profile_values_that_cannot_be_carried_are_refused(field, value):
    with pytest.raises(UnsafeParameter):
        ModemConfig(**{field: value})
