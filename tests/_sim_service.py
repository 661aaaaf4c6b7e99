"""GatewayService in-process on the emulators, run until its sensor-time duration ends."""

from __future__ import annotations

import asyncio
from pathlib import Path

from gyrogate.app.config import GatewaySettings
from gyrogate.app.sim_devices import open_sim_devices
from gyrogate.daemon.sdnotify import Notifier
from gyrogate.daemon.service import GatewayService


def run_sim_service(
    data_dir: Path,
    settings: GatewaySettings,
    scenario: str | Path,
    *,
    start_s: float,
    duration_s: float,
    speed: float = 1.0,
) -> GatewayService:
    """The service on `scenario` from start_s for duration_s of sensor time (not wall time:
    a loaded machine gets fewer frames, never a different end)."""
    svc = GatewayService(
        settings,
        lambda: open_sim_devices(settings, str(scenario), speed=speed, start_s=start_s),
        data_dir=data_dir,
        run_dir=data_dir,
        duration_s=duration_s,
        notifier=Notifier(""),
        mode="sim",
    )

    async def main() -> None:
        async with svc:
            await svc.wait_stopped()

    asyncio.run(main())
    return svc
