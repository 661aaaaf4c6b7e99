"""The distribution: the folder-to-namespace mapping, and a wheel that works on its own."""

import os
import subprocess
import sys
import tomllib
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_folder_is_listed_and_mapped():
    tool = _pyproject()["tool"]["setuptools"]
    listed = set(tool["packages"])
    mapping = tool["package-dir"]
    found = set()
    for top, prefix in mapping.items():
        base = ROOT / prefix
        for init in base.rglob("__init__.py"):
            rel = init.parent.relative_to(base)
            found.add(".".join([top, *rel.parts]) if rel.parts else top)
    assert found == listed, f"unlisted: {found - listed}, listed but missing: {listed - found}"


def test_scenarios_ship_as_package_data():
    assert list((ROOT / "sim" / "scenarios").glob("*.toml")), "no scenario files"
    data = _pyproject()["tool"]["setuptools"]["package-data"]
    assert "*.toml" in data["gyrogate.sim.scenarios"]


@pytest.mark.slow
def test_wheel_installs_into_a_fresh_venv_and_runs(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--outdir", str(dist), str(ROOT)],
        check=True,
        capture_output=True,
    )
    (wheel,) = dist.glob("gyrogate-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in ("leaflet.js", "leaflet.css", "LICENSE", "images/marker-icon.png"):
        assert f"gyrogate/fleet/static/leaflet/{name}" in names, name
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    bin_dir = env_dir / "bin"
    subprocess.run(
        [str(bin_dir / "python"), "-m", "pip", "install", "--quiet", str(wheel)],
        check=True,
        capture_output=True,
    )
    # Run from an unrelated folder so nothing resolves to the source tree.
    clean_env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    run = dict(cwd=tmp_path, env=clean_env, capture_output=True, text=True, timeout=300)
    version = subprocess.run([str(bin_dir / "gyrogate"), "--version"], **run)
    assert version.returncode == 0, version.stderr
    assert version.stdout.startswith("gyrogate ")
    out_dir = tmp_path / "drive"
    drive = subprocess.run(
        [str(bin_dir / "gyrogate"), "sim", "drive", "--scenario", "paper10", "--out", str(out_dir)],
        **run,
    )
    assert drive.returncode == 0, drive.stderr
    for name in ("imu.csv", "gps.csv", "truth.csv"):
        header = (out_dir / name).read_text().splitlines()[0]
        assert header.startswith("t,")
    imu_header = (out_dir / "imu.csv").read_text().splitlines()[0]
    assert imu_header == "t,gx,gy,gz,ax,ay,az,mx,my,mz"


def test_leaflet_ships_as_package_data():
    data = _pyproject()["tool"]["setuptools"]["package-data"]["gyrogate.fleet"]
    base = ROOT / "fleet"
    shipped = {p for glob in data for p in base.glob(glob)}
    for name in ("leaflet.js", "leaflet.css", "LICENSE", "images/layers.png"):
        assert base / "static" / "leaflet" / name in shipped, name
