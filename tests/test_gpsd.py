"""The gpsd-compatible output: encoders (pure) and the server through real TCP and UDP."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import socket
import threading

import pynmea2
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gyrogate.drivers.gps.sky import GpsSky, SkySatellite
from gyrogate.gpsd import protocol as gj
from gyrogate.gpsd.server import GpsdServer, run_in_thread
from gyrogate.gpsd.settings import GpsdSettings, parse_target
from gyrogate.records import GpsFix, HeadingRecord
from tests._gpsd_tools import lines_until, process, tool

T0 = 1_780_000_000.25  # 2026-05-28T20:26:40.250Z


def _fix(valid: bool = True, alt: float = 550.0) -> GpsFix:
    return GpsFix(T0, 42.6977, 23.3219, alt, 13.5, 361.5 if valid else math.nan, valid, 0.9, 8)


def _record(heading: float = 87.25, mag_ok: bool = True) -> HeadingRecord:
    return HeadingRecord(
        vehicle="car-001",
        t_unix_s=T0,
        lat_deg=42.6977,
        lon_deg=23.3219,
        speed_mps=13.5,
        cog_deg=88.0,
        heading_deg=heading,
        heading_sigma_deg=1.5,
        pitch_deg=-1.25,
        roll_deg=0.5,
        gyro_bias_dps=(0.0, 0.0, 0.01),
        mag_ok=mag_ok,
        gps_ok=True,
        method="fused",
    )


# --- encoders -----------------------------------------------------------------------------


def test_tpv_of_a_3d_fix():
    obj = gj.tpv(_fix(), "/dev/ttyAMA0")
    assert obj["class"] == "TPV" and obj["device"] == "/dev/ttyAMA0"
    assert obj["mode"] == 3 and obj["time"] == "2026-05-28T20:26:40.250Z"
    assert obj["lat"] == pytest.approx(42.6977) and obj["lon"] == pytest.approx(23.3219)
    assert obj["speed"] == 13.5 and obj["altMSL"] == 550.0
    assert obj["track"] == pytest.approx(1.5)  # wrapped into [0, 360)


def test_tpv_without_altitude_is_2d_and_without_fix_mode_1():
    assert gj.tpv(_fix(alt=math.nan))["mode"] == 2
    no_fix = gj.tpv(_fix(valid=False))
    assert no_fix["mode"] == 1 and "lat" not in no_fix and "time" in no_fix
    assert gj.tpv(None)["mode"] == 1


def test_att_carries_heading_pitch_roll_and_magnetometer_status():
    obj = gj.att(_record(heading=-0.5))
    assert obj["class"] == "ATT" and obj["heading"] == 359.5
    assert obj["pitch"] == -1.25 and obj["roll"] == 0.5 and obj["mag_st"] == "N"
    assert gj.att(_record(mag_ok=False))["mag_st"] == "M"
    assert "heading" not in gj.att(_record(heading=math.nan))


def test_encode_is_one_json_line_and_refuses_nan():
    line = gj.encode(gj.version())
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    assert json.loads(line)["proto_major"] == 3
    with pytest.raises(ValueError):
        gj.encode({"class": "TPV", "lat": math.nan})


@given(st.floats(min_value=-720, max_value=720, allow_nan=False))
def test_hchdt_parses_with_pynmea2_and_its_checksum(heading):
    line = gj.hchdt(heading).decode()
    assert line.endswith("\r\n")
    msg = pynmea2.parse(line.strip(), check=True)
    assert msg.sentence_type == "HDT" and msg.talker == "HC"
    value = float(msg.heading)
    assert 0.0 <= value < 360.0
    diff = (value - heading) % 360.0
    assert min(diff, 360.0 - diff) <= 0.05 + 1e-9


def test_hchdt_known_checksum_and_no_heading():
    assert gj.hchdt(12.34) == b"$HCHDT,12.3,T*19\r\n"
    with pytest.raises(ValueError):
        gj.hchdt(math.nan)


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ('?WATCH={"enable":true,"json":true};', ("WATCH", {"enable": True, "json": True})),
        ("?VERSION;", ("VERSION", {})),
        ("?POLL;\n", ("POLL", {})),
        ("?watch", ("WATCH", {})),
    ],
)
def test_parse_command(line, expected):
    assert gj.parse_command(line) == expected


@given(st.text(max_size=60))
def test_parse_command_never_raises_anything_but_value_error(text):
    with contextlib.suppress(ValueError):
        gj.parse_command(text)


def test_settings_target():
    assert parse_target("127.0.0.1:10110") == ("127.0.0.1", 10110)
    assert parse_target("[::1]:10110") == ("::1", 10110)
    for bad in ("host", "host:", ":80", "h:99999"):
        with pytest.raises(ValueError):
            parse_target(bad)
    with pytest.raises(ValueError):
        GpsdSettings(hdt_udp="nowhere")


# --- the server ---------------------------------------------------------------------------


async def _read_json(reader: asyncio.StreamReader) -> dict:
    return json.loads(await asyncio.wait_for(reader.readline(), 5.0))


async def _until(reader: asyncio.StreamReader, cls: str) -> dict:
    for _ in range(20):
        obj = await _read_json(reader)
        if obj["class"] == cls:
            return obj
    raise AssertionError(f"no {cls}")


def test_watch_then_tpv_and_att_stream():
    async def main() -> None:
        async with GpsdServer(port=0, device_path="/dev/ttyAMA0") as server:
            reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
            version = await _read_json(reader)
            assert version["class"] == "VERSION" and version["proto_major"] == 3
            server.publish(_fix(), _record())  # before WATCH: not sent to this client
            writer.write(b'?WATCH={"enable":true,"json":true};\n')
            devices = await _read_json(reader)
            assert devices["class"] == "DEVICES"
            assert devices["devices"][0]["path"] == "/dev/ttyAMA0"
            watch = await _read_json(reader)
            assert watch["class"] == "WATCH" and watch["enable"] is True
            server.publish(_fix(), _record(heading=123.4))
            tpv = await _read_json(reader)
            att = await _read_json(reader)
            assert tpv["class"] == "TPV" and tpv["mode"] == 3
            assert att["class"] == "ATT" and att["heading"] == 123.4
            writer.write(b"?POLL;\n")
            poll = await _until(reader, "POLL")
            assert poll["tpv"][0]["lat"] == pytest.approx(42.6977)
            assert poll["att"][0]["heading"] == 123.4
            writer.write(b'?WATCH={"enable":false};\n')
            assert (await _until(reader, "WATCH"))["enable"] is False
            server.publish(_fix(), _record())
            writer.write(b"?VERSION;\n")
            # Nothing streamed after the unwatch: the next line is the VERSION answer.
            assert (await _read_json(reader))["class"] == "VERSION"
            writer.write(b"?BOGUS;\n")
            assert (await _read_json(reader))["class"] == "ERROR"
            assert server.stats.bad_commands == 1
            writer.close()

    asyncio.run(main())


def test_nmea_watchers_and_udp_target_get_hchdt():
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(5.0)

    async def main() -> None:
        target = udp.getsockname()
        async with GpsdServer(port=0, hdt_udp=target) as server:
            reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
            await _read_json(reader)
            writer.write(b'?WATCH={"enable":true,"json":true,"nmea":true}\n')
            assert (await _until(reader, "WATCH"))["nmea"] is True
            server.publish(None, _record(heading=45.0))
            assert (await _read_json(reader))["class"] == "ATT"
            line = await asyncio.wait_for(reader.readline(), 5.0)
            assert line == gj.hchdt(45.0)
            writer.close()
        assert server.stats.hdt_datagrams == 1

    asyncio.run(main())
    assert udp.recv(100) == gj.hchdt(45.0)
    udp.close()


def test_a_client_that_does_not_read_loses_old_lines_not_the_server():
    async def main() -> None:
        async with GpsdServer(port=0, queue_lines=8) as server:
            slow_r, slow_w = await asyncio.open_connection("127.0.0.1", server.port)
            slow_w.write(b'?WATCH={"enable":true}\n')
            await _until(slow_r, "WATCH")
            # The kernel buffers absorb a few hundred kB; publish well beyond that.
            for _ in range(20_000):
                server.publish(_fix(), _record())
                if server.stats.lines_dropped:
                    break
                await asyncio.sleep(0)
            assert server.stats.lines_dropped > 0
            fast_r, fast_w = await asyncio.open_connection("127.0.0.1", server.port)
            assert (await _read_json(fast_r))["class"] == "VERSION"
            fast_w.close()
            slow_w.close()

    asyncio.run(main())


def test_publish_from_another_thread_with_the_server_in_its_own_thread():
    server = GpsdServer(port=0)
    thread, loop = run_in_thread(server)
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5.0) as sock:
            f = sock.makefile("rwb")
            assert json.loads(f.readline())["class"] == "VERSION"
            f.write(b'?WATCH={"enable":true,"json":true};\n')
            f.flush()
            assert json.loads(f.readline())["class"] == "DEVICES"
            assert json.loads(f.readline())["class"] == "WATCH"
            publisher = threading.Thread(target=server.publish, args=(_fix(), None))
            publisher.start()
            publisher.join()
            assert json.loads(f.readline())["class"] == "TPV"
    finally:
        asyncio.run_coroutine_threadsafe(server.stop(), loop).result(5.0)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5.0)
    assert server.stats.clients == 0


def test_server_from_settings():
    settings = GpsdSettings(enabled=True, host="127.0.0.1", port=0, hdt_udp="127.0.0.1:10110")
    server = GpsdServer.from_settings(settings, "/dev/ttyAMA0")
    assert (server.host, server.port, server.hdt_udp) == ("127.0.0.1", 0, ("127.0.0.1", 10110))
    assert server.device_path == "/dev/ttyAMA0"
    assert GpsdServer.from_settings(GpsdSettings()).hdt_udp is None


def test_a_real_gpsd_client_library_reads_tpv_and_att():
    gpsdclient = pytest.importorskip("gpsdclient")
    with _serving(moving=False) as server:
        seen: dict[str, dict] = {}
        with gpsdclient.GPSDClient(port=server.port, timeout=5) as client:
            for report in client.dict_stream(filter=["TPV", "ATT"]):
                seen.setdefault(report["class"], report)
                if len(seen) == 2:
                    break
        assert seen["TPV"]["lat"] == pytest.approx(42.6977)
        assert seen["TPV"]["time"].year == 2026  # parsed as gpsd's time format
        assert seen["ATT"]["heading"] == 271.5


# --- SKY, error estimates, NMEA watchers ------------------------------------------------------

SKY = GpsSky(
    satellites=(
        SkySatellite(12, 71.0, 156.0, 47.0, True),
        SkySatellite(25, 63.0, 287.0, 45.0, True),
        SkySatellite(14, 52.0, 52.0, 43.0, True),
        SkySatellite(31, 45.0, 210.0, 41.0, True),
        SkySatellite(18, 12.0, 15.0, math.nan, False),
    ),
    pdop=1.44,
    hdop=0.9,
    vdop=1.12,
    geoid_sep_m=40.0,
)


def test_tpv_carries_altitude_above_the_ellipsoid_and_error_estimates():
    before = GpsFix(T0 - 1.0, 42.6977, 23.3219, 549.5, 13.5, 88.0, True, 0.9, 8)
    obj = gj.tpv(_fix(), sky=SKY, previous=before)
    assert obj["altMSL"] == 550.0 and obj["geoidSep"] == 40.0 and obj["altHAE"] == 590.0
    assert obj["alt"] == 550.0  # deprecated, kept for old clients
    assert obj["climb"] == pytest.approx(0.5)
    # gpsd's error model (95 %): DOP x 15 m (x, y), 23 m (v), 19 m (h); 5 ms; 0.2 m/s
    assert obj["epx"] == obj["epy"] == pytest.approx(0.9 / math.sqrt(2) * 15.0, abs=1e-3)
    assert obj["epv"] == pytest.approx(1.12 * 23.0, abs=1e-3)
    assert obj["eph"] == pytest.approx(0.9 * 19.0, abs=1e-3)
    assert obj["ept"] == 0.005 and obj["eps"] == 0.2
    plain = gj.tpv(_fix())  # no sky: no geoid separation, VDOP from HDOP, no climb
    assert "altHAE" not in plain and "geoidSep" not in plain and "climb" not in plain
    assert plain["epv"] == pytest.approx(1.5 * 0.9 * 23.0, abs=1e-3)


def test_sky_lists_the_satellites_and_counts_them():
    obj = gj.sky(SKY, T0, "/dev/ttyAMA0")
    assert obj["class"] == "SKY" and obj["time"] == "2026-05-28T20:26:40.250Z"
    assert (obj["nSat"], obj["uSat"], obj["hdop"], obj["pdop"]) == (5, 4, 0.9, 1.44)
    first, last = obj["satellites"][0], obj["satellites"][-1]
    assert first == {
        "PRN": 12,
        "el": 71.0,
        "az": 156.0,
        "ss": 47.0,
        "used": True,
        "gnssid": 0,
        "svid": 12,
    }
    assert last["ss"] == 0.0 and last["used"] is False  # in view, not tracked
    assert gj.encode(obj).count(b"\n") == 1


def test_nmea_of_a_fix_parses_back():
    rmc, gga = (pynmea2.parse(line.decode().strip(), check=True) for line in gj.nmea(_fix(), SKY))
    assert rmc.sentence_type == "RMC" and rmc.status == "A"
    assert rmc.latitude == pytest.approx(42.6977, abs=1e-6)
    assert float(rmc.spd_over_grnd) * 1852 / 3600 == pytest.approx(13.5, abs=1e-3)
    assert gga.sentence_type == "GGA" and gga.gps_qual == 1 and gga.num_sats == "08"
    assert float(gga.altitude) == 550.0 and float(gga.geo_sep) == 40.0
    no_fix = pynmea2.parse(gj.nmea(_fix(valid=False))[0].decode().strip(), check=True)
    assert no_fix.status == "V"


def test_nmea_watch_answers_json_false_and_sends_only_nmea():
    async def main() -> None:
        async with GpsdServer(port=0) as server:
            reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
            await _read_json(reader)
            writer.write(b'?WATCH={"nmea":true};\n')
            watch = await _until(reader, "WATCH")
            assert watch["enable"] is True and watch["nmea"] is True and watch["json"] is False
            server.publish(_fix(), _record(heading=45.0), SKY)
            lines = [await asyncio.wait_for(reader.readline(), 5.0) for _ in range(3)]
            assert [line[:6] for line in lines] == [b"$GPRMC", b"$GPGGA", b"$HCHDT"]
            assert lines[2] == gj.hchdt(45.0)
            writer.write(b"?POLL;\n")
            poll = await _until(reader, "POLL")
            assert poll["sky"][0]["uSat"] == 4 and poll["tpv"][0]["altHAE"] == 590.0
            writer.close()
        assert server.stats.sky_sent == 1

    asyncio.run(main())


# --- real gpsd clients: gpspipe, gpxlogger ----------------------------------------------------


@contextlib.contextmanager
def _serving(heading: bool = True, moving: bool = True):
    """Our server in its own thread, publishing a fix (moving: a new time and place each
    time), SKY and ATT every 50 ms."""
    server = GpsdServer(port=0)
    thread, loop = run_in_thread(server)
    stop = threading.Event()

    def publish() -> None:
        k = 0
        while not stop.wait(0.05):
            fix = GpsFix(
                T0 + k, 42.6977 + k * 1e-5, 23.3219, 550.0 + k * 0.1, 13.5, 0.0, True, 0.9, 4
            )
            server.publish(fix, _record(heading=271.5) if heading else None, SKY)
            k += 1

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        yield server
    finally:
        stop.set()
        publisher.join(5.0)
        asyncio.run_coroutine_threadsafe(server.stop(), loop).result(5.0)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5.0)


def test_gpspipe_w_reads_tpv_with_errors_and_sky():
    import subprocess

    gpspipe = tool("gpspipe")
    with (
        _serving() as server,
        process([gpspipe, "-w", f"127.0.0.1:{server.port}"], stdout=subprocess.PIPE) as proc,
    ):
        lines = lines_until(proc, lambda seen: sum(b'"class":"SKY"' in ln for ln in seen) >= 2)
    objs = [json.loads(ln) for ln in lines if ln.startswith(b"{")]
    tpv = next(o for o in objs if o["class"] == "TPV")
    sky = next(o for o in objs if o["class"] == "SKY")
    for key in ("eph", "epx", "epy", "epv", "ept", "eps", "altHAE", "geoidSep"):
        assert key in tpv, key
    assert sky["uSat"] == 4 and len(sky["satellites"]) == 5


def test_gpspipe_r_gets_pure_nmea_with_the_heading():
    import subprocess

    gpspipe = tool("gpspipe")
    with (
        _serving() as server,
        process([gpspipe, "-r", f"127.0.0.1:{server.port}"], stdout=subprocess.PIPE) as proc,
    ):
        lines = lines_until(
            proc, lambda seen: {ln[:6] for ln in seen} >= {b"$GPRMC", b"$GPGGA", b"$HCHDT"}
        )
    nmea = [ln.strip() for ln in lines if ln.startswith(b"$")]
    for line in nmea:
        pynmea2.parse(line.decode(), check=True)
    # After the answers to its WATCH, gpspipe -r sees nothing but NMEA.
    watch_at = next(i for i, ln in enumerate(lines) if b'"class":"WATCH"' in ln)
    assert all(ln.startswith(b"$") for ln in lines[watch_at + 1 :] if ln.strip())
    assert json.loads(lines[watch_at])["json"] is False


def test_gpxlogger_writes_elevation_satellites_and_hdop(tmp_path):
    import subprocess
    import time
    import xml.etree.ElementTree as ET

    gpxlogger = tool("gpxlogger")
    out = tmp_path / "track.gpx"
    ns = {"g": "http://www.topografix.com/GPX/1/1"}
    with (
        _serving(heading=False) as server,
        process(
            [gpxlogger, "-f", str(out), f"127.0.0.1:{server.port}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        ),
    ):
        deadline = time.monotonic() + 60.0
        text = ""
        while time.monotonic() < deadline and text.count("<sat>") < 2:
            time.sleep(0.2)
            text = out.read_text() if out.exists() else ""
    assert text.count("<sat>") >= 2, text[-500:]
    if "</gpx>" not in text:  # stopped mid-track: close the elements it left open
        text += "  </trkseg>\n </trk>\n</gpx>\n"
    points = ET.fromstring(text).findall(".//g:trkpt", ns)
    with_sat = [p for p in points if p.find("g:sat", ns) is not None]
    point = with_sat[0]
    assert float(point.find("g:ele", ns).text) == pytest.approx(590.0, abs=5.0)  # altHAE
    assert point.find("g:sat", ns).text == "4"
    assert float(point.find("g:hdop", ns).text) == pytest.approx(0.9)
    assert float(point.get("lat")) == pytest.approx(42.6977, abs=0.01)


def test_gpsdclient_reads_sky():
    gpsdclient = pytest.importorskip("gpsdclient")
    with _serving() as server, gpsdclient.GPSDClient(port=server.port, timeout=5) as client:
        for report in client.dict_stream(filter=["SKY"]):
            assert report["uSat"] == 4 and report["satellites"][0]["PRN"] == 12
            break
