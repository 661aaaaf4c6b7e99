"""GatewayService in-process on the emulators: it leaves no task or thread behind, and a
sensor absent at start delays readiness without ending the service."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

from gyrogate.app.config import GatewaySettings
from gyrogate.app.sim_devices import open_sim_devices
from gyrogate.daemon.record_policy import RecordPolicySettings
from gyrogate.daemon.sdnotify import Notifier
from gyrogate.daemon.service import GatewayService
from gyrogate.storage import BlockStore
from gyrogate.storage.recording import database_path

_OUR_THREADS = ("gyrogate-",)


def _ours() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith(_OUR_THREADS)]


def _service(tmp_path: Path, **sim) -> GatewayService:
    # Every 1 Hz candidate saved: the test counts the records of a few sensor seconds.
    s = GatewaySettings(records=RecordPolicySettings(policy="every_second"))
    return GatewayService(
        s,
        lambda: open_sim_devices(s, "paper10", speed=5.0, start_s=sim.pop("start_s", 30.0), **sim),
        data_dir=tmp_path,
        run_dir=tmp_path,
        notifier=Notifier(""),
        mode="sim",
    )


def test_service_runs_and_leaves_nothing_running(tmp_path: Path) -> None:
    svc = _service(tmp_path)

    async def main() -> set:
        async with svc:
            # Until five records are stored, however slowly a loaded machine gets there.
            for _ in range(600):
                if svc.writer.records_written >= 5:
                    break
                await asyncio.sleep(0.1)
        return {t for t in asyncio.all_tasks() if t is not asyncio.current_task()}

    left = asyncio.run(main())
    assert left == set()
    assert _ours() == []
    assert svc.exit_code == 0
    with BlockStore.open(database_path(tmp_path), read_only=True) as store:
        frames = sum(len(b) for b in store.iter_blocks())
        assert frames == svc.acq.stats.polls
        assert store.outbox_count() >= 5


def test_absent_sensor_delays_ready_and_stops_cleanly(tmp_path: Path) -> None:
    svc = _service(tmp_path, start_s=0.0, imu_faults=[(0.0, "unplug")])

    async def main() -> None:
        async with svc:
            await asyncio.sleep(1.0)
            assert not svc.status()["ready"]
            assert svc.sensor.state == "lost" and svc.sensor.reprobes >= 2

    asyncio.run(main())
    assert svc.acq is None and _ours() == []
    assert any("probe failed" in e["error"] for e in svc.errors)


def test_sensor_plugged_in_after_start_gets_ready(tmp_path: Path) -> None:
    svc = _service(tmp_path, start_s=0.0, imu_faults=[(0.0, "unplug"), (3.0, "replug")])

    async def main() -> None:
        async with svc:
            await asyncio.sleep(0.3)
            assert not svc.status()["ready"]
            for _ in range(60):
                if svc.status()["ready"] and svc.acq.stats.blocks >= 3:
                    break
                await asyncio.sleep(0.1)
            assert svc.status()["ready"]
            assert svc.sensor.state == "ok" and svc.sensor.recoveries == 1

    asyncio.run(main())
    assert _ours() == []


def test_watchdog_pings_stop_when_acquisition_stalls(tmp_path: Path, monkeypatch) -> None:
    import socket

    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.setblocking(False)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # pings every 0.1 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    s = GatewaySettings()
    svc = GatewayService(
        s,
        lambda: open_sim_devices(s, "paper10", speed=5.0, start_s=30.0),
        data_dir=tmp_path,
        run_dir=tmp_path,
        notifier=Notifier(str(path)),
        mode="sim",
    )

    def pings() -> int:
        n = 0
        while True:
            try:
                n += b"WATCHDOG=1" in sock.recv(4096)
            except BlockingIOError:
                return n

    async def main() -> tuple[int, int]:
        async with svc:
            while not svc.ready:
                await asyncio.sleep(0.05)
            await asyncio.sleep(1.0)
            flowing = pings()
            svc.acq.stop()  # the acquisition stalls: no more polls, no more blocks
            await asyncio.sleep(0.3)
            pings()
            await asyncio.sleep(2.5)
            return flowing, pings()

    try:
        flowing, stalled = asyncio.run(main())
    finally:
        sock.close()
    assert flowing >= 5
    assert stalled == 0


def test_daemon_threads_are_named_and_only_the_storage_thread_touches_the_store(
    tmp_path: Path, monkeypatch
) -> None:
    from gyrogate.daemon.threads import CHECK_ENV, IO_THREAD, STORE_THREAD

    monkeypatch.setenv(CHECK_ENV, "1")
    before = set(threading.enumerate())
    svc = _service(tmp_path)

    def kernel_name(t: threading.Thread) -> str:
        return Path(f"/proc/self/task/{t.native_id}/comm").read_text().strip()

    async def main() -> tuple[set[str], str]:
        names: set[str] = set()
        async with svc:
            for _ in range(30):  # blocks, records, fixes, status: every kind of store call
                await asyncio.sleep(0.1)
                names |= {t.name for t in threading.enumerate() if t not in before}
            assert svc.status()["ready"]
            await svc.in_storage(lambda: None)
            ours = [
                t for t in threading.enumerate() if t.name.startswith((STORE_THREAD, IO_THREAD))
            ]
            seen_by_top = {t.name[:15]: kernel_name(t) for t in ours}
        return names, seen_by_top

    names, seen_by_top = asyncio.run(main())
    # what top -H and ps -L show: the name, as much of it as the kernel keeps
    assert (STORE_THREAD + "_0")[:15] in seen_by_top and any(
        n.startswith(IO_THREAD) for n in seen_by_top
    )
    assert all(k == v for k, v in seen_by_top.items()), seen_by_top
    assert names, "the daemon started no thread"
    assert all(n.startswith(_OUR_THREADS) for n in names), sorted(names)
    assert any(n.startswith(STORE_THREAD) for n in names)
    assert svc.store is None  # closed; its guard kept count while it ran
    guard = svc.store_guard
    assert guard.calls > 20
    assert guard.violations == []


def test_an_estimator_error_on_a_fix_is_the_estimators_and_the_gps_goes_on(
    tmp_path: Path,
) -> None:
    svc = _service(tmp_path)

    async def main() -> tuple[int, int, dict]:
        async with svc:
            for _ in range(100):
                if svc.pipeline is not None and svc.gps.fixes > 0:
                    break
                await asyncio.sleep(0.05)

            def broken(fix) -> None:
                raise RuntimeError("a bug in the estimator")

            svc.pipeline.add_fix = broken
            fixes_then = svc.gps.fixes
            await asyncio.sleep(1.5)  # 7.5 s of the drive at 5x: 1 Hz fixes keep coming
            return fixes_then, svc.gps.fixes, svc.status()

    fixes_then, fixes_now, status = asyncio.run(main())
    assert fixes_now >= fixes_then + 3
    assert status["gps"]["reopens"] == 0 and status["gps"]["state"] == "ok"
    assert status["estimate"]["errors"] >= 3
    errors = [e["error"] for e in svc.errors]
    assert any(e.startswith("estimator: ") for e in errors), errors
    assert not any("gps" in e.lower() for e in errors), errors


def test_a_refused_transfer_is_an_unreadable_poll_and_a_defect_restarts_the_sensor(
    tmp_path: Path,
) -> None:
    # The bus refuses 20 transfers (EIO, as spidev does on a sensor unplugged): 20 polls read
    # as unreadable frames and the loop goes on. Then the read path raises something else
    # (a defect): the acquisition thread ends, the sensor component fails, and the restart
    # rule probes again and starts a new thread; samples flow on. Before, either left the
    # daemon running without samples until systemd's watchdog killed it.
    s = GatewaySettings(records=RecordPolicySettings(policy="every_second"))
    faults = {"refused": 0, "defect": False}

    def devices():
        dev = open_sim_devices(s, "paper10", speed=5.0, start_s=30.0)
        spi = dev.extra["spi"]
        xfer2 = spi.xfer2

        def flaky(*args):
            # Only the polls fail: a DIAG_STAT or configuration read on another thread must
            # not take a fault meant for them.
            if threading.current_thread().name != "gyrogate-acq":
                return xfer2(*args)
            if faults["refused"] > 0:
                faults["refused"] -= 1
                raise OSError(5, "Input/output error")
            if faults["defect"]:
                faults["defect"] = False
                raise RuntimeError("a defect in the read path")
            return xfer2(*args)

        spi.xfer2 = flaky  # the driver's reader takes the bus's xfer2 when it is made
        return dev

    svc = GatewayService(
        s, devices, data_dir=tmp_path, run_dir=tmp_path, notifier=Notifier(""), mode="sim"
    )

    async def until(cond, timeout_s: float = 60.0) -> None:
        for _ in range(int(timeout_s / 0.05)):
            if cond():
                return
            await asyncio.sleep(0.05)
        raise AssertionError("not reached")

    async def main() -> tuple[dict, object, object]:
        async with svc:
            await until(lambda: svc.acq is not None and svc.acq.stats.polls > 100)
            first = svc.acq
            faults["refused"] = 20
            await until(lambda: faults["refused"] == 0)
            polls = first.stats.polls
            await until(lambda: first.stats.polls > polls + 50)
            assert first.stats.read_errors == 20
            assert first.stats.last_read_error is None  # reads came back
            assert first.stats.failure is None
            faults["defect"] = True
            await until(lambda: svc.acq is not None and svc.acq is not first)
            second = svc.acq
            await until(lambda: second.stats.polls > 100)
            return svc.status(), first, second

    status, first, second = asyncio.run(main())
    assert first.stats.failure == "RuntimeError: a defect in the read path"
    assert status["components"]["sensor"]["restarts"] == 1
    assert "a defect in the read path" in status["components"]["sensor"]["last_error"]
    assert status["acquisition"]["read_errors"] == 0  # the new thread's
    assert second.stats.read_errors == 0
    assert _ours() == []
