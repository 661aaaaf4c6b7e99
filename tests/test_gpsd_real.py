"""Debian's real gpsd on the GPS emulator's pty, in its default mode (it identifies the
u-blox, switches NMEA off and asks for UBX NAV messages), read with the real gpspipe."""

from __future__ import annotations

import datetime as dt
import json
import math
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest
from pyubx2 import ecef2llh

from gyrogate.records import GpsFix
from gyrogate.sim.gps import GpsEmulator
from gyrogate.sim.world import World
from tests._gpsd_tools import lines_until, process, tool

pytestmark = pytest.mark.slow


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextmanager
def gpsd_on(device: str, *options: str) -> Iterator[int]:
    """gpsd in the foreground on `device`, polling it without waiting for a client."""
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        args = [tool("gpsd"), "-N", "-n", "-S", str(port), "-F", f"{tmp}/gpsd.sock", *options]
        args.append(device)
        with process(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL):
            deadline = time.monotonic() + 30.0
            while True:
                try:
                    socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.1)
            yield port


def read_until(
    proc: subprocess.Popen, done: Callable[[dict], bool], timeout_s: float = 60.0
) -> list[dict]:
    """JSON objects from a gpspipe -w until `done` says so (AssertionError on timeout)."""
    objs: list[dict] = []

    def more(lines: list[bytes]) -> bool:
        for line in lines[len(objs_lines) :]:
            objs_lines.append(line)
            if line.startswith(b"{"):
                objs.append(json.loads(line))
                if done(objs[-1]):
                    return True
        return False

    objs_lines: list[bytes] = []
    lines_until(proc, more, timeout_s)
    return objs


class Recording:
    """The world's GPS, keeping every fix the emulator asked for, by receiver time (ms)."""

    def __init__(self, world: World) -> None:
        self.source = world.gps_source()
        self.fixes: dict[int, GpsFix] = {}

    def fix(self, t_s: float) -> GpsFix:
        fix = self.source.fix(t_s)
        self.fixes[round(fix.t_unix_s * 1000.0)] = fix
        return fix


def unix_ms(iso: str) -> int:
    moment = dt.datetime.fromisoformat(iso.replace("Z", "+00:00"))
    return round(moment.timestamp() * 1000.0)


def test_gpsd_default_mode_gets_3d_fixes_and_sky_from_the_emulator():
    world = World.from_scenario("paper10")
    source = Recording(world)
    with GpsEmulator(source) as emu, gpsd_on(emu.port) as port:
        with process([tool("gpspipe"), "-w", f"127.0.0.1:{port}"], stdout=subprocess.PIPE) as pipe:
            state: dict[str, object] = {}

            def done(obj: dict) -> bool:
                if obj["class"] == "DEVICE" and obj.get("driver") == "u-blox":
                    state["device"] = obj
                elif "device" in state and obj["class"] == "TPV" and "ecefx" in obj:
                    state.setdefault("tpv", obj)  # ECEF: from UBX-NAV-SOL, not from NMEA
                elif "tpv" in state and obj["class"] == "SKY" and obj.get("satellites"):
                    state["sky"] = obj
                return "sky" in state

            read_until(pipe, done)
        nmea_rates = emu.message_rates
        protocols = emu.protocols_out
        nav_rates = emu.nav_rates
        naks = emu.stats.naks
    device, tpv, sky = state["device"], state["tpv"], state["sky"]
    assert "7.03" in device["subtype"] and "00040007" in device["subtype"]
    # gpsd switched the receiver to binary: NMEA off, NAV-SOL and NAV-SVINFO on.
    assert set(nmea_rates.values()) == {0}
    assert protocols == {"UBX", "NMEA"}  # gpsd leaves the port's NMEA out on, each sentence off
    assert nav_rates["SOL"] == 1 and nav_rates["SVINFO"] == 1 and nav_rates["DOP"] == 1
    assert naks > 0  # what a u-blox 6 lacks (NAV-PVT, NAV-SAT, NAV-EOE, NAV-TIMELS)

    assert tpv["mode"] == 3
    # NAV-SOL's ECEF position is this epoch's fix (pyubx2 converts it back independently).
    sent = source.fixes[unix_ms(tpv["time"])]
    lat, lon, height = ecef2llh(tpv["ecefx"], tpv["ecefy"], tpv["ecefz"])
    assert (lat, lon) == pytest.approx((sent.lat_deg, sent.lon_deg), abs=1e-6)
    assert height == pytest.approx(sent.alt_m + 40.0, abs=0.05)  # geoid 40 m
    # gpsd 3.22 derives lat/lon from that ECEF only while its merged fix has none, so the
    # TPV may repeat an earlier epoch's position: it is one the receiver reported, to the
    # resolution of NMEA (1e-5 minute), and the simulated car was there.
    reported = min(
        source.fixes.values(),
        key=lambda f: abs(f.lat_deg - tpv["lat"]) + abs(f.lon_deg - tpv["lon"]),
    )
    assert tpv["lat"] == pytest.approx(reported.lat_deg, abs=2e-7)
    assert tpv["lon"] == pytest.approx(reported.lon_deg, abs=2e-7)
    t_s = reported.t_unix_s - world.scenario.gps.t0_unix_s
    lat_true = world.truth.column("lat_deg", [t_s])[0]
    lon_true = world.truth.column("lon_deg", [t_s])[0]
    north_m = (tpv["lat"] - lat_true) * 111_132.0
    east_m = (tpv["lon"] - lon_true) * 111_320.0 * math.cos(math.radians(lat_true))
    assert math.hypot(north_m, east_m) < 20.0  # 2 m (1 sigma) noise and 0.2 s latency

    used = [s for s in sky["satellites"] if s["used"]]
    assert len(used) == sent.num_sats and len(sky["satellites"]) > len(used)
    assert sky["hdop"] == pytest.approx(sent.hdop, abs=0.01)


def test_gpsd_read_only_leaves_the_receiver_in_nmea():
    """gpsd -b sends nothing: the receiver stays as it powered up and gpsd reads its NMEA."""
    with GpsEmulator() as emu, gpsd_on(emu.port, "-b") as port:
        with process([tool("gpspipe"), "-w", f"127.0.0.1:{port}"], stdout=subprocess.PIPE) as pipe:
            seen = read_until(pipe, lambda o: o["class"] == "TPV" and o.get("mode") == 3)
        received = emu.stats.ubx_received
        rates = emu.message_rates
    tpv = seen[-1]
    assert tpv["lat"] == pytest.approx(42.6977, abs=1e-6)
    assert tpv["lon"] == pytest.approx(23.3219, abs=1e-6)
    assert received == 0 and set(rates.values()) == {1}
