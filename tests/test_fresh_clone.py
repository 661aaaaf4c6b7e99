"""The README's quick start on a clean checkout: `make demo` creates the venv and runs."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.field
def test_make_demo_on_a_fresh_clone(tmp_path):
    if shutil.which("git") is None or shutil.which("make") is None:
        pytest.skip("git and make are needed for the fresh-clone test")
    clone = tmp_path / "gyrogate"
    subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True)
    readme = (clone / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("```", 2)[1]
    assert [ln for ln in quick.splitlines() if ln.strip()] == ["make demo", "make test"]
    result = subprocess.run(
        ["make", "demo", "DEMO_ARGS=--minutes 1 --speed 5"],
        cwd=clone,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert (clone / ".venv" / "bin" / "gyrogate").exists()
    out = result.stdout
    assert "where things are:" in out
    assert (clone / "build" / "demo" / "report.png").stat().st_size > 10_000
    assert (clone / "build" / "demo" / "recording" / "status.json").exists()
    stored = int(out.split("fleet: ", 1)[1].split(" records stored", 1)[0])
    # a minute of driving under the record policy (a record per turn, per 30 s or 300 m moving),
    # through modem, broker and fleet
    assert stored >= 5
