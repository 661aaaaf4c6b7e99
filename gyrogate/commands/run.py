"""`gyrogate run`: the gateway daemon, on the car's devices or on the emulators.

`gyrogate run --config FILE` is systemd's ExecStart (Type=notify). `gyrogate run --sim
SCENARIO` runs the same service on FakeSpiDev and the GPS emulator (app/sim_devices.py; see
daemon/README.md for what --speed means), with the database and status.json under --data-dir.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

from gyrogate.errors import UsageError
from gyrogate.log import get_logger

IMU_FAULT_HELP = (
    "FakeSpiDev fault at simulated time T (s of the drive): T:unplug, T:replug, T:stuck, "
    "T:unstick, T:alarm:BITS, T:supply:VOLTS; repeatable"
)
GPS_FAULT_HELP = (
    "GPS emulator fault at simulated time T: T:silence:DURATION_S, T:no_fix:DURATION_S, "
    "T:garbage:N_BYTES, T:truncate:COUNT, T:bad_checksum:COUNT; repeatable"
)


def finite_float(text: str) -> float:
    """argparse type: a number, never NaN or infinite (both slip past every `<=` check)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "run",
        help="the gateway daemon (systemd ExecStart), or the same on the emulators",
        description="Record the IMU and GPS, estimate the heading, queue heading records. "
        "SIGTERM stops it cleanly (exit 0), SIGHUP rereads --config.",
    )
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--config", metavar="FILE", help="configuration TOML (the car)")
    where.add_argument(
        "--sim", metavar="SCENARIO", help="run on the emulators, on this scenario (name or file)"
    )
    parser.add_argument(
        "--sim-config", metavar="FILE", help="with --sim: settings TOML to use (optional)"
    )
    parser.add_argument(
        "--data-dir",
        help="database and state (default: storage.data_dir; with --sim: ./gyrogate-sim)",
    )
    parser.add_argument(
        "--run-dir",
        help="where status.json goes (default $RUNTIME_DIRECTORY or /run/gyrogate; "
        "with --sim: the data directory)",
    )
    parser.add_argument(
        "--speed", type=finite_float, default=1.0, help="with --sim: simulated seconds per second"
    )
    parser.add_argument(
        "--start-s",
        type=finite_float,
        default=0.0,
        help="with --sim: where in the drive to start (s)",
    )
    parser.add_argument("--seed", type=int, help="with --sim: override the scenario's seed")
    parser.add_argument(
        "--duration",
        type=finite_float,
        metavar="S",
        help="stop after S seconds of sensor time (simulated seconds with --sim)",
    )
    parser.add_argument(
        "--drain-s",
        type=finite_float,
        default=0.0,
        metavar="S",
        help="with --duration and the uplink: after the duration, wait up to S seconds for "
        "the outbox to empty (every record acknowledged) before exiting; a signal ends the "
        "wait. Default 0: exit at once (what is not sent stays in the outbox)",
    )
    parser.add_argument(
        "--declination",
        metavar="DEG|wmm",
        help="override estimator.declination_deg: degrees east positive, or `wmm`: from the "
        "World Magnetic Model as on the car (with --sim: instead of the scenario's)",
    )
    parser.add_argument("--rate-hz", type=finite_float, help="override imu.rate_hz (Hz)")
    parser.add_argument("--method", help="override estimator.method")
    parser.add_argument(
        "--max-page-count",
        type=int,
        help="SQLite page budget of the database (4 KiB pages): a small card, for tests",
    )
    parser.add_argument(
        "--imu-fault", action="append", default=[], metavar="T:ACTION[:ARG]", help=IMU_FAULT_HELP
    )
    parser.add_argument(
        "--gps-fault", action="append", default=[], metavar="T:KIND[:ARG]", help=GPS_FAULT_HELP
    )
    parser.add_argument("--quiet", action="store_true", help="no live status line on a terminal")
    parser.set_defaults(func=_run)


def parse_imu_fault(text: str) -> tuple[Any, ...]:
    parts = text.split(":")
    try:
        t = float(parts[0])
    except ValueError:
        raise UsageError(f"--imu-fault {text!r}: expected T:ACTION[:ARG]") from None
    if len(parts) < 2:
        raise UsageError(f"--imu-fault {text!r}: expected T:ACTION[:ARG]")
    args: list[Any] = []
    for a in parts[2:]:
        try:
            args.append(int(a, 0))
        except ValueError:
            try:
                args.append(float(a))
            except ValueError:
                raise UsageError(f"--imu-fault {text!r}: bad argument {a!r}") from None
    return (t, parts[1], *args)


def parse_gps_fault(text: str):
    from gyrogate.sim.gps import GpsFault

    parts = text.split(":")
    try:
        t = float(parts[0])
        kind = parts[1]
        arg = float(parts[2]) if len(parts) > 2 else None
    except (ValueError, IndexError):
        raise UsageError(f"--gps-fault {text!r}: expected T:KIND[:ARG]") from None
    if kind in ("silence", "no_fix"):
        return GpsFault(t, kind, duration_s=arg or 0.0)
    if kind == "garbage":
        return GpsFault(t, kind, n_bytes=int(arg or 32))
    if kind in ("truncate", "bad_checksum"):
        return GpsFault(t, kind, count=int(arg or 1))
    raise UsageError(f"--gps-fault {text!r}: unknown kind {kind!r}")


def _settings(args: argparse.Namespace):
    from dataclasses import replace

    from gyrogate.app.config import GatewaySettings
    from gyrogate.settings import load_settings_file

    path = args.config or args.sim_config
    settings = load_settings_file(GatewaySettings, path) if path else GatewaySettings()
    if args.sim and not _has_table(path, "uplink"):
        # The car's modem port means nothing on the emulators: --sim runs the uplink only
        # when --sim-config has an [uplink] table (a LeonEmulator pty, or transport direct).
        settings = replace(settings, uplink=replace(settings.uplink, enabled=False))
    decl = getattr(args, "declination", None)
    if decl is not None:
        from gyrogate.daemon.declination import WMM, parse_declination

        value = parse_declination(decl)
        # wmm: unset, so that it comes from the model
        deg = None if value == WMM else value
        settings = replace(settings, estimator=replace(settings.estimator, declination_deg=deg))
    if args.rate_hz is not None:
        if not 1.0 <= args.rate_hz <= 819.2:
            raise UsageError(f"--rate-hz {args.rate_hz} is outside 1..819.2 Hz")
        settings = replace(settings, imu=replace(settings.imu, rate_hz=float(args.rate_hz)))
    if args.method is not None:
        from gyrogate.estimator.api import METHODS

        if args.method not in METHODS:
            raise UsageError(f"--method {args.method}: known are {', '.join(METHODS)}")
        settings = replace(settings, estimator=replace(settings.estimator, method=args.method))
    return settings


def _reloader(path: str | None):
    """SIGHUP's settings: the file reread whole (the same checks as at the start)."""
    if not path:
        return None
    from gyrogate.app.config import GatewaySettings
    from gyrogate.settings import load_settings_file

    return lambda: load_settings_file(GatewaySettings, path)


def _has_table(path: str | None, name: str) -> bool:
    import tomllib

    if not path:
        return False
    try:
        return isinstance(tomllib.loads(Path(path).read_text(encoding="utf-8")).get(name), dict)
    except (OSError, tomllib.TOMLDecodeError):
        return False


def _run(args: argparse.Namespace) -> int:

    from gyrogate.daemon.devices import open_car_devices
    from gyrogate.daemon.service import GatewayService
    from gyrogate.daemon.status import default_run_dir
    from gyrogate.log import configure_logging

    if args.speed <= 0:
        raise UsageError("--speed must be positive")
    if args.duration is not None and args.duration <= 0:
        raise UsageError("--duration must be positive")
    if args.drain_s < 0:
        raise UsageError("--drain-s must not be negative")
    if args.config and (args.imu_fault or args.gps_fault or args.speed != 1.0):
        raise UsageError("--speed, --imu-fault and --gps-fault go with --sim")
    settings = _settings(args)
    configure_logging(settings.log.level)
    if args.sim:
        from gyrogate.app.sim_devices import open_sim_devices
        from gyrogate.sim.scenario import load_scenario

        try:
            load_scenario(args.sim)
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise UsageError(f"--sim {args.sim}: {exc}") from None
        imu_faults = [parse_imu_fault(f) for f in args.imu_fault]
        gps_faults = [parse_gps_fault(f) for f in args.gps_fault]
        data_dir = Path(args.data_dir or "gyrogate-sim")
        run_dir = Path(args.run_dir) if args.run_dir else data_dir

        def open_devices():
            return open_sim_devices(
                settings,
                args.sim,
                speed=args.speed,
                start_s=args.start_s,
                imu_faults=imu_faults,
                gps_faults=gps_faults,
                seed=args.seed,
            )

        mode = "sim"
    else:
        data_dir = Path(args.data_dir or settings.storage.data_dir)
        run_dir = Path(args.run_dir or settings.daemon.run_dir or default_run_dir())

        def open_devices():
            return open_car_devices(settings)

        mode = "car"
    store_options = {}
    if args.max_page_count:
        store_options["max_page_count"] = args.max_page_count
    service = GatewayService(
        settings,
        open_devices,
        data_dir=data_dir,
        run_dir=run_dir,
        reload_settings=_reloader(args.config or args.sim_config),
        duration_s=args.duration,
        store_options=store_options,
        mode=mode,
        drain_s=args.drain_s,
        # The car: an unset declination comes from the WMM. --sim: the scenario's, unless
        # --declination wmm.
        declination_from_wmm=(
            settings.estimator.declination_deg is None
            and (not args.sim or (args.declination or "").strip().lower() == "wmm")
        ),
    )
    live = sys.stdout.isatty() and not args.quiet

    async def main() -> int:
        service.install_signal_handlers()
        async with service:
            while not await service.sleep(0.5):
                if live:
                    from gyrogate.daemon.status import status_line

                    print("\r" + status_line(service.status()).ljust(100), end="", flush=True)
        if live:
            print()
        return service.exit_code

    try:
        code = _run_loop(main())
    except (OSError, RuntimeError) as exc:
        # A device that cannot be opened at all (no spidev, no node, no permission): one line,
        # exit 1, and systemd's Restart= tries again.
        print(f"gyrogate run: {exc}", file=sys.stderr)
        return 1
    _exit_past_stuck_threads(code)
    return code


def _run_loop(coro: Any) -> int:
    """asyncio.run without its wait for the default executor's threads at the end: a worker
    thread can sit in a third-party blocking call (paho's loop_stop joining a network thread
    stuck on the modem link) long after everything of ours is closed."""
    loop = asyncio.new_event_loop()
    try:
        return loop.run_until_complete(coro)
    finally:
        # an async generator that will not close (RuntimeError) must not hide the exit code
        with contextlib.suppress(RuntimeError):
            loop.run_until_complete(loop.shutdown_asyncgens())
        loop.close()  # shuts the executor down without waiting


def _exit_past_stuck_threads(code: int) -> None:
    """The service has stopped, committed and closed everything; if a non-daemon thread is
    still alive it is such a stuck call, and the interpreter's exit would join it forever
    (systemd's stop timeout, a SIGKILL). Exit now instead."""
    main = threading.main_thread()
    deadline = time.monotonic() + 1.0  # idle executor workers take a moment to wind down
    for t in [t for t in threading.enumerate() if t is not main and not t.daemon]:
        t.join(max(0.0, deadline - time.monotonic()))
    stuck = [t for t in threading.enumerate() if t is not main and not t.daemon and t.is_alive()]
    if stuck:
        get_logger(__name__).warning(
            "daemon.exit_past_stuck_threads", threads=[t.name for t in stuck][:8]
        )
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
