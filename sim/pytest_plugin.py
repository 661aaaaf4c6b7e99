"""pytest plugin: simulated gyrogate devices as fixtures, for our CI and for yours.

Installed with the `gyrogate` distribution and loaded automatically (entry point `pytest11`).

Fixtures
- `fake_adis16405`: a `FakeSpiDev` (drop-in for `spidev.SpiDev`) with an ADIS16405 on it,
  opened as bus 0, device 0.
- `gps_emulator`: a running `GpsEmulator`, a u-blox 6 on a pseudo-terminal (NMEA at
  power-up, UBX as configured); `gps_emulator.port` is the path to open with pyserial.
- `gps_serial`: a `serial.Serial` already opened on that port at the emulator's baud.
- `adis16405_factory`, `gps_emulator_factory`: make more of them, with keyword arguments;
  everything made is closed at teardown.

Configure per test with markers (keyword arguments as for the factories):

    @pytest.mark.gyrogate_adis16405(scenario="paper10", speed=20, faults=[(2.0, "unplug")])
    @pytest.mark.gyrogate_gps(scenario="paper10", rate_hz=5, baud=115200)

`scenario` is a shipped scenario name or a TOML path (the device then senses that drive);
`seed` overrides the scenario's; `speed` runs simulated time that many times faster than
real time (default 1, real time); `clock` passes a clock object instead (e.g. a shared
`gyrogate.sim.clock.ManualClock`); other keywords go to `FakeSpiDev` / `GpsEmulator`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest

MARK_ADIS = "gyrogate_adis16405"
MARK_GPS = "gyrogate_gps"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{MARK_ADIS}(**kwargs): configure the fake_adis16405 fixture"
    )
    config.addinivalue_line("markers", f"{MARK_GPS}(**kwargs): configure the gps_emulator fixture")


def _clock(kwargs: dict[str, Any]) -> Any:
    from gyrogate.sim.clock import RealClock, ScaledClock

    if "clock" in kwargs:
        return kwargs.pop("clock")
    speed = kwargs.pop("speed", 1.0)
    return RealClock() if speed == 1.0 else ScaledClock(speed)


def _world(kwargs: dict[str, Any]) -> Any:
    scenario = kwargs.pop("scenario", None)
    seed = kwargs.pop("seed", None)
    if scenario is None:
        return None
    from gyrogate.sim.world import World

    return World.from_scenario(scenario, seed=seed)


def _marker_kwargs(request: pytest.FixtureRequest, name: str) -> dict[str, Any]:
    marker = request.node.get_closest_marker(name)
    return dict(marker.kwargs) if marker else {}


@pytest.fixture
def adis16405_factory() -> Iterator[Callable[..., Any]]:
    from gyrogate.sim.adis16405 import FakeSpiDev

    made: list[Any] = []

    def make(**kwargs: Any) -> FakeSpiDev:
        clock = _clock(kwargs)
        world = _world(kwargs)
        if world is not None:
            kwargs.setdefault("source", world.imu_source())
        dev = FakeSpiDev(0, 0, clock=clock, **kwargs)
        made.append(dev)
        return dev

    yield make
    for dev in made:
        dev.close()


@pytest.fixture
def fake_adis16405(request: pytest.FixtureRequest, adis16405_factory: Callable[..., Any]) -> Any:
    return adis16405_factory(**_marker_kwargs(request, MARK_ADIS))


@pytest.fixture
def gps_emulator_factory() -> Iterator[Callable[..., Any]]:
    from gyrogate.sim.gps import GpsEmulator

    made: list[Any] = []

    def make(**kwargs: Any) -> GpsEmulator:
        clock = _clock(kwargs)
        world = _world(kwargs)
        if world is not None:
            kwargs.setdefault("source", world.gps_source())
        emulator = GpsEmulator(clock=clock, **kwargs)
        made.append(emulator)
        emulator.start()
        return emulator

    yield make
    for emulator in made:
        emulator.close()


@pytest.fixture
def gps_emulator(request: pytest.FixtureRequest, gps_emulator_factory: Callable[..., Any]) -> Any:
    return gps_emulator_factory(**_marker_kwargs(request, MARK_GPS))


@pytest.fixture
def gps_serial(gps_emulator: Any) -> Iterator[Any]:
    import serial

    port = serial.Serial(gps_emulator.port, baudrate=gps_emulator.baud, timeout=0.2)
    yield port
    port.close()
