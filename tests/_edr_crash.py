"""A process that records the events5 minor collision with the real EDR component, for the
power-loss test: prints `PRE_COMMITTED <id>` once the pre-trigger window is committed, then
writes one post-trigger block per line read on stdin (`POST_COMMITTED <n>` after each
commit), so the test decides how far the capture got when it sends SIGKILL.

    python tests/_edr_crash.py EDR_FILE
"""

from __future__ import annotations

import concurrent.futures
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from _edr_blocks import EmulatedCar

from gyrogate.daemon.edr_component import EdrComponent
from gyrogate.storage.edr import EdrSettings, EdrStore
from gyrogate.storage.event_outbox import EventOutbox

COLLISION_S = 192.0
PRE_S = 2.0


def main(path: str) -> int:
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="storage")
    settings = EdrSettings(pre_s=PRE_S, post_s=5.0)
    store = pool.submit(EdrStore.open, path, settings).result()
    outbox = pool.submit(EventOutbox.open, path).result()
    jobs: list[concurrent.futures.Future] = []
    committed: list[int] = []

    def run_in_storage(fn, *args):
        jobs.append(pool.submit(fn, *args))

    car = EmulatedCar("events5", t_start_s=COLLISION_S - PRE_S - 1.0)
    comp = EdrComponent(
        vehicle="car-001",
        gyro_range_dps=car.gyro_range_dps,
        mounting=car.imu.mounting,
        run_in_storage=run_in_storage,
        edr_settings=settings,
        store=store,
        outbox=outbox,
        on_pre_committed=committed.append,
    )
    announced = False
    posted = 0
    for block, fixes in car.blocks(COLLISION_S + 10.0):
        for f in fixes:
            comp.add_fix(f)
        capturing = comp.recorder.capture is not None
        if capturing and announced and not sys.stdin.readline():
            return 1
        comp.add_block(block)
        for job in jobs:
            job.result()
        jobs.clear()
        if committed and not announced:
            announced = True
            print(f"PRE_COMMITTED {committed[0]}", flush=True)
        elif announced and capturing:
            posted += 1
            print(f"POST_COMMITTED {posted}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1]))
