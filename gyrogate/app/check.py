"""The installer's check: probe the car's devices and say what works and what to fix.

One row per check (OK / WARN / FAIL, the value measured, a hint for what is not OK):
- SPI (ADIS16405): PROD_ID, self-test, supply voltage, temperature;
- GPS (LEA-6S): NMEA flowing, the baud it speaks at, a fix;
- modem (LEON-G100): AT, SIM, registration, signal, PDP context (activated with the
  configured APN, then released).
No row FAILs: exit code 0 (WARN is not a failure: a fix or a signal may come later).

It composes the drivers, the uplink's modem configuration and the full configuration, so it
lives in the app layer; `gyrogate check` (gyrogate/commands/check.py) parses the arguments
and prints the table. `sim_devices` opens the same probes on the emulators (FakeSpiDev,
GpsEmulator, LeonEmulator), each in one of the faults of `SIM_FAULTS` when asked, so that an
installer can see what each failure looks like and the tests can check the rows.

The drivers and emulators are imported where they are used: `gyrogate --help` imports this
module for `SIM_FAULTS` and stays fast.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol, TypeVar

if TYPE_CHECKING:
    from gyrogate.app.config import GatewaySettings
    from gyrogate.drivers.adis16405 import Adis16405
    from gyrogate.drivers.gps import GpsReceiver
    from gyrogate.drivers.leon_g100.engine import AtEngine
    from gyrogate.drivers.leon_g100.modem import Modem, ModemState
    from gyrogate.records import GpsFix
    from gyrogate.uplink.settings import ModemSettings

__all__ = [
    "DEFAULT_CONFIG",
    "SIM_FAULTS",
    "CheckOptions",
    "Openers",
    "Row",
    "Status",
    "car_openers",
    "check_gps",
    "check_imu",
    "check_modem",
    "exit_code",
    "load_settings",
    "run_checks",
    "sim_devices",
]

Status = Literal["OK", "WARN", "FAIL"]

SUPPLY_MIN_V, SUPPLY_MAX_V = 4.75, 5.25  # ADIS16405 supply range (DIAG_STAT flags outside)
TEMP_MIN_C, TEMP_MAX_C = -40.0, 85.0  # operating range
SIGNAL_WEAK_DBM = -95  # GSM: below this a GPRS link is slow and drops
SIGNAL_UNUSABLE_DBM = -105

DEFAULT_CONFIG = Path("/etc/gyrogate/gyrogate.toml")


@dataclass(frozen=True)
class Row:
    group: str
    check: str
    status: Status
    value: str
    hint: str = ""


@dataclass(frozen=True)
class CheckOptions:
    """gps_timeout_s: wait for NMEA and a fix (s). baud_probe_s: listen per baud when the
    line carries bytes but no NMEA (s). registration_timeout_s: wait for the network (s).
    pdp_timeout_s: wait for the PDP context (s)."""

    gps_timeout_s: float = 5.0
    baud_probe_s: float = 1.5
    registration_timeout_s: float = 30.0
    pdp_timeout_s: float = 60.0


class ModemPort(Protocol):
    """What the check needs of the modem's serial port (pyserial's Serial has both)."""

    def fileno(self) -> int: ...

    def close(self) -> None: ...


Openers = tuple["Callable[[], Adis16405]", "Callable[[], GpsReceiver]", "Callable[[], ModemPort]"]

_T = TypeVar("_T")


# --- SPI ----------------------------------------------------------------------------------


def check_imu(imu: Adis16405) -> list[Row]:
    """PROD_ID, self-test, supply and temperature of an Adis16405 driver."""
    from gyrogate.drivers.adis16405.device import Adis16405Error, ProbeError

    g = "spi"
    try:
        prod_id = imu.probe(timeout_s=0.3)
    except ProbeError as exc:
        hint = str(exc)
        if exc.value == 0xFFFF:
            hint += "; check the cable, the 5 V supply and [imu] spi_bus/spi_device"
        rows = [Row(g, "PROD_ID", "FAIL", f"0x{exc.value:04X}", hint)]
        reason = "not run: no ADIS16405 answered"
        return rows + [Row(g, c, "FAIL", "-", reason) for c in ("self-test", "supply", "temp")]
    except OSError as exc:
        return [Row(g, "PROD_ID", "FAIL", "-", f"SPI transfer failed: {exc}")]
    rows = [Row(g, "PROD_ID", "OK", f"0x{prod_id:04X} (ADIS16405 on {imu.bus_name})")]
    try:
        result = imu.self_test()
        if result.passed:
            rows.append(Row(g, "self-test", "OK", "passed"))
        else:
            rows.append(
                Row(
                    g,
                    "self-test",
                    "FAIL",
                    f"DIAG_STAT 0x{result.diag.word:04X} ({', '.join(result.diag.flags)})",
                    "an inertial sensor failed its self-test: keep the car still and rerun; "
                    "if it persists the part is damaged",
                )
            )
    except Adis16405Error as exc:
        rows.append(Row(g, "self-test", "FAIL", "did not finish", str(exc)))
    frame = imu.burst_read()
    if not frame.valid:
        rows += [
            Row(g, c, "FAIL", "-", "burst read returned no data (all ones or zeros)")
            for c in ("supply", "temp")
        ]
        return rows
    v = frame.supply_v
    if SUPPLY_MIN_V <= v <= SUPPLY_MAX_V:
        rows.append(Row(g, "supply", "OK", f"{v:.3f} V"))
    else:
        rows.append(
            Row(
                g,
                "supply",
                "FAIL",
                f"{v:.3f} V",
                f"outside {SUPPLY_MIN_V}..{SUPPLY_MAX_V} V: check the regulator and the "
                "supply wiring (a long thin cable drops voltage)",
            )
        )
    t = frame.temp_c
    if TEMP_MIN_C <= t <= TEMP_MAX_C:
        rows.append(Row(g, "temp", "OK", f"{t:.1f} C"))
    else:
        rows.append(
            Row(g, "temp", "WARN", f"{t:.1f} C", f"outside {TEMP_MIN_C:g}..{TEMP_MAX_C:g} C")
        )
    return rows


# --- GPS ----------------------------------------------------------------------------------


def check_gps(receiver: GpsReceiver, baud: int, options: CheckOptions) -> list[Row]:
    """NMEA, baud and fix of a GpsReceiver open at `baud`."""
    from gyrogate.drivers.gps import ubx

    g = "gps"
    start = time.monotonic()
    deadline = start + options.gps_timeout_s
    fixes: list[GpsFix] = []
    while time.monotonic() < deadline:
        fixes += receiver.poll(0.2)
        if any(f.valid for f in fixes):
            break
    elapsed = time.monotonic() - start
    stats = receiver.stats
    rows: list[Row] = []
    if stats.sentences:
        rows.append(
            Row(
                g,
                "NMEA",
                "OK",
                f"{stats.sentences} sentences, {stats.bytes_read} B in {elapsed:.1f} s",
            )
        )
        rows.append(Row(g, "baud", "OK", f"{baud}"))
    elif stats.bytes_read:
        rows.append(
            Row(
                g,
                "NMEA",
                "FAIL",
                f"{stats.bytes_read} B, no sentence",
                "bytes arrive but no NMEA: the baud is wrong (see the baud row)",
            )
        )
        found = None
        for other in ubx.STANDARD_BAUDS:
            if other == baud:
                continue
            receiver.listen_at(other)
            before = receiver.stats.sentences
            receiver.poll(options.baud_probe_s)
            if receiver.stats.sentences > before:
                found = other
                break
        receiver.listen_at(baud)
        if found is not None:
            rows.append(
                Row(
                    g,
                    "baud",
                    "FAIL",
                    f"NMEA at {found}, configured {baud}",
                    f"set [gps] baud = {found} in the configuration",
                )
            )
        else:
            rows.append(
                Row(
                    g,
                    "baud",
                    "FAIL",
                    f"no NMEA at {', '.join(map(str, ubx.STANDARD_BAUDS))}",
                    "noise on the line: check the TX/RX wiring and the ground",
                )
            )
    else:
        rows.append(
            Row(
                g,
                "NMEA",
                "FAIL",
                f"silent for {elapsed:.1f} s",
                f"nothing on {receiver.name}: check [gps] port, the receiver's power and "
                "that its TX goes to the board's RX",
            )
        )
        rows.append(Row(g, "baud", "FAIL", "-", "not measured: the line is silent"))
    valid = [f for f in fixes if f.valid]
    if valid:
        f = valid[-1]
        sats = f" {f.num_sats} sats" if f.num_sats else ""
        hdop = f" hdop {f.hdop:.1f}" if math.isfinite(f.hdop) else ""
        rows.append(Row(g, "fix", "OK", f"{f.lat_deg:.5f}, {f.lon_deg:.5f},{sats}{hdop}"))
    elif fixes:
        rows.append(
            Row(
                g,
                "fix",
                "WARN",
                f"no fix in {len(fixes)} epochs",
                "the antenna needs open sky; a cold start takes ~30 s or more: rerun later",
            )
        )
    else:
        rows.append(Row(g, "fix", "FAIL", "no epoch", "no navigation data: fix NMEA first"))
    return rows


# --- modem --------------------------------------------------------------------------------


async def check_modem(
    engine: AtEngine, modem_settings: ModemSettings, options: CheckOptions
) -> list[Row]:
    """AT, SIM, registration, signal and PDP: one bring-up of the modem driver (Modem, as
    the service brings it up) through an AtEngine (started), each row from where it got."""
    from gyrogate.drivers.leon_g100.engine import AtError
    from gyrogate.drivers.leon_g100.modem import Modem
    from gyrogate.drivers.leon_g100.sockets import ModemSockets
    from gyrogate.secrets import resolve_spec
    from gyrogate.uplink.service import modem_config

    ms = modem_settings
    g = "modem"
    try:
        password = resolve_spec("uplink.modem.password", ms.password) if ms.password else ""
        config = replace(
            modem_config(replace(ms, password=password)),
            registration_timeout_s=options.registration_timeout_s,
            sync_attempts=3,
            sync_timeout_s=1.0,
        )
    except ValueError as exc:  # an APN, user or password the modem could not be sent
        reason = f"not run: [uplink.modem] apn/user/password cannot be sent: {exc}"
        return [Row(g, c, "FAIL", "-", reason) for c in ("AT", "SIM", "network", "signal", "PDP")]
    modem = Modem(engine, ModemSockets(engine), config)
    failed: ModemState | None = None
    error = ""
    try:
        await modem.bring_up_once()
    except (AtError, ValueError, TimeoutError) as exc:
        failed, error = modem.state, str(exc)
    try:
        return await _modem_rows_from(modem, failed, error, ms)
    finally:
        if modem.activated_pdp:  # leave the modem as the service expects to find it
            from gyrogate.drivers.leon_g100 import at

            with contextlib.suppress(AtError):
                await engine.command(at.cmd_pdp_deactivate())


_REGISTRATION: dict[int | None, str] = {  # +CREG <stat>; None: never answered
    0: "not searching",
    1: "home",
    2: "searching",
    3: "denied",
    4: "unknown",
    5: "roaming",
}


async def _modem_rows_from(
    modem: Modem, failed: ModemState | None, error: str, ms: ModemSettings
) -> list[Row]:
    from gyrogate.drivers.leon_g100 import at
    from gyrogate.drivers.leon_g100.engine import AtError
    from gyrogate.drivers.leon_g100.modem import ModemState as S

    g = "modem"
    if failed is S.SYNC:
        hint = (
            f"nothing answers AT on {ms.port} at {ms.baud} baud: check the modem's power and "
            "PWR_ON, the wiring and [uplink.modem] baud"
        )
        reason = "not run: the modem does not answer"
        rows = [Row(g, "AT", "FAIL", "no answer", hint)]
        return rows + [Row(g, c, "FAIL", "-", reason) for c in ("SIM", "network", "signal", "PDP")]
    if failed is S.CONFIG:
        rows = [Row(g, "AT", "FAIL", error, "the modem answers AT but refuses ATE0/AT+CMEE=2")]
        reason = "not run: the modem refuses its configuration"
        return rows + [Row(g, c, "FAIL", "-", reason) for c in ("SIM", "network", "signal", "PDP")]
    rows = [Row(g, "AT", "OK", f"{ms.port} at {ms.baud}")]
    if failed is S.SIM:
        if "not ready" in error:
            value, hint = (
                "not ready",
                "the SIM wants a PIN/PUK: unlock it in a phone or disable the PIN",
            )
        else:
            value, hint = error, "insert or reseat the SIM card"
        reason = "not run: no SIM"
        rows.append(Row(g, "SIM", "FAIL", value, hint))
        return rows + [Row(g, c, "FAIL", "-", reason) for c in ("network", "signal", "PDP")]
    rows.append(Row(g, "SIM", "OK", "READY"))
    stat = modem.registration
    registered = failed is not S.REGISTERING
    if registered:
        rows.append(Row(g, "network", "OK", _REGISTRATION.get(stat, str(stat))))
    else:
        hint = (
            "the network refuses the SIM: check that it is activated and has data"
            if stat == 3
            else "no network: check the antenna and coverage; is the SIM's operator here?"
        )
        rows.append(Row(g, "network", "FAIL", _REGISTRATION.get(stat, str(stat)), hint))
    dbm = modem.rssi_dbm
    if dbm is None:  # not measured by the bring-up (it stopped before): measured here
        try:
            dbm, _ = at.parse_csq((await modem.engine.command("AT+CSQ")).info("+CSQ:"))
        except (AtError, ValueError):
            dbm = None
    if dbm is None:
        rows.append(Row(g, "signal", "WARN", "unknown", "no signal measured: antenna connected?"))
    elif dbm >= SIGNAL_WEAK_DBM:
        rows.append(Row(g, "signal", "OK", f"{dbm} dBm"))
    else:
        status: Status = "FAIL" if dbm < SIGNAL_UNUSABLE_DBM else "WARN"
        rows.append(Row(g, "signal", status, f"{dbm} dBm", "weak: move or replace the GSM antenna"))
    if not registered:
        rows.append(Row(g, "PDP", "FAIL", "-", "not run: not registered"))
    elif failed is not None:
        hint = (
            f"no data context with APN {ms.apn!r}: check [uplink.modem] apn/user/password "
            "with the operator and that the SIM has data"
        )
        rows.append(Row(g, "PDP", "FAIL", error, hint))
    else:
        rows.append(Row(g, "PDP", "OK", f"IP {modem.ip} (APN {ms.apn!r})"))
    return rows


# --- running the checks -------------------------------------------------------------------


def run_checks(
    open_imu: Callable[[], Adis16405],
    open_gps: Callable[[], GpsReceiver],
    open_modem_port: Callable[[], ModemPort],
    settings: GatewaySettings,
    options: CheckOptions,
) -> list[Row]:
    """All rows: each group's opener failing (no such device, permission) is one FAIL row."""
    rows: list[Row] = []
    imu = _opened("spi", "PROD_ID", open_imu, rows, "[imu] spi_bus/spi_device; group spi")
    if imu is not None:
        try:
            rows += check_imu(imu)
        finally:
            imu.close()
    gps = _opened("gps", "NMEA", open_gps, rows, "[gps] port; group dialout")
    if gps is not None:
        try:
            rows += check_gps(gps, settings.gps.baud, options)
        finally:
            gps.close()
    port = _opened("modem", "AT", open_modem_port, rows, "[uplink.modem] port; group dialout")
    if port is not None:
        try:
            rows += asyncio.run(_modem_rows(port, settings.uplink.modem, options))
        finally:
            port.close()
    return rows


def _opened(
    group: str, check: str, opener: Callable[[], _T], rows: list[Row], where: str
) -> _T | None:
    try:
        return opener()
    except Exception as exc:
        # Broad on purpose: whatever keeps a device from opening (no such file, permission,
        # spidev not installed, a driver's own error) is this row's answer, shown with the
        # reason and where to look, not a crash that hides the other devices' rows.
        rows.append(Row(group, check, "FAIL", "cannot open", f"{exc}; check {where}"))
        return None


async def _modem_rows(
    port: ModemPort, modem_settings: ModemSettings, options: CheckOptions
) -> list[Row]:
    from gyrogate.drivers.leon_g100.engine import AtEngine
    from gyrogate.uplink.service import engine_timeouts

    timeouts_s = {
        **engine_timeouts(modem_settings),
        "AT+CGATT=1": options.pdp_timeout_s,
        "AT+UPSDA": options.pdp_timeout_s,
    }
    engine = AtEngine(port, timeouts_s=timeouts_s)
    await engine.start()
    try:
        return await check_modem(engine, modem_settings, options)
    finally:
        await engine.close()


def exit_code(rows: Sequence[Row]) -> int:
    """1 when a row FAILs, else 0 (WARN is not a failure)."""
    return 1 if any(r.status == "FAIL" for r in rows) else 0


# --- the car's devices and the emulators --------------------------------------------------


def load_settings(path: str | None) -> GatewaySettings:
    """The configuration in `path`; without one, DEFAULT_CONFIG if present, else the defaults."""
    from gyrogate.app.config import GatewaySettings
    from gyrogate.settings import load_settings_file

    if path is None:
        if not DEFAULT_CONFIG.exists():
            return GatewaySettings()
        path = str(DEFAULT_CONFIG)
    return load_settings_file(GatewaySettings, path)


def car_openers(settings: GatewaySettings) -> Openers:
    """Openers of the configured SPI device, GPS port and modem port."""

    def imu() -> Adis16405:
        from gyrogate.drivers.adis16405 import Adis16405

        s = settings.imu
        return Adis16405.open(s.spi_bus, s.spi_device, speed_hz=s.spi_speed_hz)

    def gps() -> GpsReceiver:
        from gyrogate.drivers.gps import GpsReceiver

        return GpsReceiver.open(settings.gps.port, settings.gps.baud)

    def modem() -> ModemPort:
        import serial

        m = settings.uplink.modem
        port: ModemPort = serial.Serial(m.port, m.baud, timeout=0)
        return port

    return imu, gps, modem


SIM_FAULTS = {
    "spi-unplugged": "the ADIS16405 leaves the bus (all-ones words)",
    "spi-self-test": "the self-test reports a failed X gyro",
    "spi-low-supply": "the supply reads 4.5 V",
    "gps-silent": "the GPS writes nothing",
    "gps-no-fix": "the GPS sends NMEA without a fix",
    "gps-wrong-baud": "the GPS speaks 38400 baud while the configuration says 9600",
    "modem-silent": "the modem ignores every command",
    "modem-no-sim": "the SIM is missing",
    "modem-no-network": "no coverage",
}


@contextlib.contextmanager
def sim_devices(faults: Sequence[str]) -> Iterator[tuple[GatewaySettings, Openers]]:
    """The configuration and openers of the emulators, each fault of SIM_FAULTS in `faults`
    injected first; the emulators run until the context ends."""
    import dataclasses

    import serial

    from gyrogate.app.config import GatewaySettings
    from gyrogate.drivers.adis16405 import Adis16405
    from gyrogate.drivers.gps import GpsReceiver
    from gyrogate.sim.adis16405 import FakeSpiDev
    from gyrogate.sim.gps import GpsEmulator
    from gyrogate.sim.leon_g100 import LeonEmulator

    spi = FakeSpiDev(0, 0)
    if "spi-unplugged" in faults:
        spi.unplug()
    if "spi-self-test" in faults:
        spi.fail_self_test()
    if "spi-low-supply" in faults:
        spi.set_supply(4.5)
    gps_emu = GpsEmulator(baud=38400 if "gps-wrong-baud" in faults else 9600)
    leon = LeonEmulator(registration_s=0.2, command_delay_s=0.002)
    with gps_emu, leon:
        if "gps-silent" in faults:
            gps_emu.silence(1e9)
        if "gps-no-fix" in faults:
            gps_emu.no_fix(1e9)
        if "modem-silent" in faults:
            leon.inject("no_reply", 1e9)
        if "modem-no-sim" in faults:
            leon.inject("no_sim", 1e9)
        if "modem-no-network" in faults:
            leon.inject("registration_lost", 1e9)
        defaults = GatewaySettings()
        settings = dataclasses.replace(
            defaults,
            gps=dataclasses.replace(defaults.gps, port=gps_emu.port, baud=9600),
            uplink=dataclasses.replace(
                defaults.uplink,
                modem=dataclasses.replace(defaults.uplink.modem, port=leon.port, baud=115200),
            ),
        )

        def modem_port() -> ModemPort:
            port: ModemPort = serial.Serial(leon.port, 115200, timeout=0)
            return port

        openers: Openers = (
            lambda: Adis16405(spi, bus_name="FakeSpiDev 0.0"),
            lambda: GpsReceiver.open(gps_emu.port, 9600),
            modem_port,
        )
        yield settings, openers
