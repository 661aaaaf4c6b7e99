"""The learned mounting in the running daemon: GatewayService in-process on mounted10 (the box
upside down and turned 30 deg, the gateway not told) shows the estimator's mounting in
status.json and `gyrogate status`; with the mounting configured ([imu] mounting, the
scenario's `imu.mounting`) the estimator is told it and checks it instead of learning it."""

from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path

from gyrogate.app.config import GatewaySettings
from gyrogate.cli import main
from gyrogate.daemon.status import read_status

sys.path.insert(0, str(Path(__file__).parent))

from _sim_service import run_sim_service

# sensor time, not wall time, ends each run
DURATION_S = 30.0


def _run(tmp_path: Path, scenario: str | Path) -> dict:
    svc = run_sim_service(
        tmp_path, GatewaySettings(), scenario, start_s=0.0, duration_s=DURATION_S, speed=3.0
    )
    assert svc.exit_code == 0
    return read_status(tmp_path)["estimate"]["mounting"]


def test_the_learned_mounting_is_in_status_and_gyrogate_status(tmp_path: Path, capsys) -> None:
    m = _run(tmp_path, "mounted10")
    assert m["given"] is False
    # upside down: gravity gives the roll within the first standstill
    assert abs(abs(m["roll_deg"]) - 180.0) < 10.0
    assert {"pitch_deg", "yaw_deg", "sigma_deg", "learned", "changes"} <= set(m)
    main(["status", "--run-dir", str(tmp_path)])
    out = capsys.readouterr().out
    assert "  mounting roll " in out and "changes" in out


def test_a_configured_mounting_is_checked_not_learned(tmp_path: Path) -> None:
    text = (resources.files("gyrogate.sim.scenarios") / "mounted10.toml").read_text("utf-8")
    # turned on its side and configured so: nothing is left for the estimator to learn
    text = text.replace("mount_rpy_deg = [180.0, 0.0, 30.0]", 'mounting = ["-y", "+x", "+z"]')
    path = tmp_path / "configured.toml"
    path.write_text(text, encoding="utf-8")
    m = _run(tmp_path / "data", path)
    assert m["given"] is True and m["given_rpy_deg"] == [0.0, 0.0, 0.0]
    assert not m["disagrees"]
