"""`gyrogate demo`: the gateway's devices on the emulators, read through the real drivers.

The simulated car is on the `paper10` course; the ADIS16405 emulator sits behind the spidev
interface and the GPS emulator on a pseudo-terminal, both following one clock.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "demo",
        help="the whole system on simulated devices, embedded defaults",
        description="Without --devices-only: the daemon on the emulated ADIS16405 and LEA-6S, "
        "its records sent through the emulated LEON-G100 modem to a local MQTT broker and a "
        "local fleet server on SQLite, through an accelerated drive with a live status line; "
        "then the report PNG of what was recorded. With --devices-only: read the simulated "
        "ADIS16405 through the real SPI driver at --rate-hz and the simulated LEA-6S through "
        "the real NMEA/UBX driver on a pseudo-terminal for --seconds, and print what was "
        "achieved.",
    )
    parser.add_argument(
        "--devices-only", action="store_true", help="only read the two emulated devices"
    )
    parser.add_argument("--out", default="build/demo", help="where the demo writes (replaced)")
    parser.add_argument(
        "--minutes", type=float, default=5.0, help="simulated minutes of driving (full demo)"
    )
    parser.add_argument(
        "--speed", type=float, default=5.0, help="simulated seconds per second (full demo)"
    )
    parser.add_argument("--seconds", type=float, default=6.0, help="how long to read (s)")
    parser.add_argument("--rate-hz", type=float, default=240.0, help="IMU poll rate (Hz)")
    parser.add_argument("--scenario", default="paper10", help="simulated drive (name or file)")
    parser.add_argument(
        "--start-s", type=float, default=60.0, help="where in the drive to start (s)"
    )
    parser.set_defaults(func=_demo)


def _status_line(text: str, final: bool = False) -> None:
    if sys.stdout.isatty():
        print("\r" + text.ljust(100), end="\n" if final else "", flush=True)
    elif final:
        print(text, flush=True)


def _demo(args: argparse.Namespace) -> int:
    if args.devices_only:
        return _devices(args)
    from gyrogate.commands.demo_system import run_system_demo

    return run_system_demo(args)


def _devices(args: argparse.Namespace) -> int:
    import numpy as np

    from gyrogate.daemon.acquisition import AcquisitionThread, RawBlock
    from gyrogate.drivers.adis16405 import Adis16405
    from gyrogate.drivers.gps import GpsReceiver
    from gyrogate.drivers.gps.receiver import GpsTimeoutError
    from gyrogate.errors import UsageError
    from gyrogate.sim.adis16405 import FakeSpiDev
    from gyrogate.sim.clock import RealClock
    from gyrogate.sim.gps import GpsEmulator
    from gyrogate.sim.world import World

    if not 1 <= args.rate_hz <= 819.2:
        raise UsageError(f"--rate-hz {args.rate_hz} is outside 1..819.2 Hz")
    if args.seconds <= 0:
        raise UsageError("--seconds must be positive")
    print(f"simulated drive: {args.scenario}, from t={args.start_s:.0f} s")
    world = World.from_scenario(args.scenario)
    clock = RealClock(start_s=args.start_s)
    spi = FakeSpiDev(0, 0, source=world.imu_source(), clock=clock)
    imu = Adis16405(spi, bus_name="emulated spidev0.0")
    product_id = imu.probe()
    test = imu.self_test()
    config = imu.configure(sample_rate_hz=819.2, filter_taps=4, gyro_range_dps=300)
    print(
        f"ADIS16405 on {imu.bus_name}: PROD_ID {product_id:#06x}, self-test "
        f"{'passed' if test.passed else 'FAILED'}; internal rate {config.sample_rate_hz:.1f} "
        f"Hz, {config.filter_taps} taps, +-{config.gyro_range_dps} deg/s"
    )

    blocks: list[RawBlock] = []
    lock = threading.Lock()

    def on_block(block: RawBlock) -> None:
        with lock:
            blocks.append(block)

    fixes = []
    with GpsEmulator(world.gps_source(), clock, rate_hz=1.0, baud=9600) as gps_emu:
        gps = GpsReceiver.open(gps_emu.port, 9600)
        gps.set_baud(115200)
        gps.configure_rate(5.0)
        print(f"LEA-6S on {gps_emu.port}: UBX CFG-PRT 115200 baud and CFG-RATE 5 Hz acknowledged")
        acq = AcquisitionThread(imu.read_burst_into, on_block, rate_hz=args.rate_hz)
        t_start = time.monotonic()
        acq.start()
        try:
            while (elapsed := time.monotonic() - t_start) < args.seconds:
                try:
                    fix = gps.read_fix(timeout_s=0.5)
                    fixes.append(fix)
                except GpsTimeoutError:
                    fix = fixes[-1] if fixes else None
                st = acq.stats
                fix_text = (
                    f"fix {fix.lat_deg:.5f},{fix.lon_deg:.5f} {fix.speed_mps:4.1f} m/s "
                    f"cog {fix.course_deg:5.1f}"
                    if fix and fix.valid
                    else "no fix"
                )
                _status_line(
                    f"[{elapsed:4.1f} s] polls {st.polls} ({st.polls / max(elapsed, 1e-9):.1f} Hz) "
                    f"missed {st.missed} | {fix_text}"
                )
        finally:
            acq.stop()
            gps_stats = gps.stats
            gps.close()
    elapsed = time.monotonic() - t_start
    st = acq.stats
    _status_line(f"read for {elapsed:.1f} s", final=True)

    words = np.concatenate([b.words for b in blocks])
    t = np.concatenate([b.t_mono_s for b in blocks])
    decoded = imu.decode_block(words)
    p50, p99 = st.lateness.percentiles_ms(50, 99)
    print(
        f"\nIMU: {st.polls} polls in {len(blocks)} blocks of {acq.block_frames}, "
        f"{(len(t) - 1) / (t[-1] - t[0]):.1f} Hz achieved (asked {args.rate_hz:g} Hz); "
        f"missed deadlines {st.missed}, lateness p50 {p50:.3f} ms p99 {p99:.3f} ms; "
        f"new data on {int(decoded.new_data.sum())}, repeated {st.repeated}; "
        f"realtime scheduling {'on' if st.realtime else 'off'}"
    )
    last = slice(-acq.block_frames, None)
    print("  last block means (car FRD axes):")
    print("    gyro  deg/s " + " ".join(f"{v:+8.3f}" for v in decoded.gyro_dps[last].mean(0)))
    print("    accel g     " + " ".join(f"{v:+8.3f}" for v in decoded.accel_g[last].mean(0)))
    print(
        "    mag   gauss " + " ".join(f"{v:+8.4f}" for v in np.nanmean(decoded.mag_gauss[last], 0))
    )
    temp_c, supply_v = decoded.temp_c[last].mean(), decoded.supply_v[last].mean()
    print(f"    temp {temp_c:.2f} C, supply {supply_v:.3f} V")
    valid = [f for f in fixes if f.valid]
    print(
        f"\nGPS: {len(fixes)} fixes ({len(valid)} valid) in {elapsed:.1f} s; "
        f"{gps_stats.sentences} sentences, bad checksums {gps_stats.bad_checksums}, "
        f"garbage bytes {gps_stats.garbage_bytes}"
    )
    for fix in valid[-3:]:
        stamp = time.strftime("%H:%M:%S", time.gmtime(fix.t_unix_s))
        print(
            f"  {stamp}.{int(fix.t_unix_s * 10) % 10} UTC  {fix.lat_deg:.6f} {fix.lon_deg:.6f}  "
            f"{fix.speed_mps:5.2f} m/s  course {fix.course_deg:6.2f} deg  hdop {fix.hdop:.1f}  "
            f"sats {fix.num_sats}"
        )
    return 0
