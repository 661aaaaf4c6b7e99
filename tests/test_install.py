"""`gyrogate install-service` into a temporary root, and back out; no systemctl is run."""

from __future__ import annotations

import re
import sys
import zipfile
from pathlib import Path

import pytest

from gyrogate.cli import main
from gyrogate.commands.config_cmd import example_toml
from gyrogate.commands.install import installed_executable, layout

ROOT = Path(__file__).resolve().parents[1]
EXE = "/opt/gyrogate/venv/bin/gyrogate"


def _install(tmp_path, *extra: str) -> int:
    return main(["install-service", "--root", str(tmp_path), "--exec", EXE, *extra])


def test_install_puts_every_file_in_place_with_execstart_rewritten(tmp_path, capsys):
    assert _install(tmp_path, "--fleet") == 0
    out = capsys.readouterr().out
    unit = (tmp_path / "etc/systemd/system/gyrogate.service").read_text()
    assert re.findall(r"^ExecStart=.*$", unit, re.M) == [
        f"ExecStart={EXE} run --config /etc/gyrogate/gyrogate.toml"
    ]
    fleet = (tmp_path / "etc/systemd/system/gyrogate-fleet.service").read_text()
    assert f"ExecStart={EXE} fleet serve" in fleet
    # The rest of the unit is the shipped one, byte for byte.
    shipped = (ROOT / "systemd/gyrogate.service").read_text()
    assert re.sub(r"^ExecStart=.*$", "", unit, flags=re.M) == re.sub(
        r"^ExecStart=.*$", "", shipped, flags=re.M
    )
    assert (tmp_path / "etc/sysusers.d/gyrogate.conf").read_text() == (
        ROOT / "systemd/sysusers.conf"
    ).read_text()
    assert (tmp_path / "etc/tmpfiles.d/gyrogate.conf").exists()
    assert (tmp_path / "etc/udev/rules.d/90-gyrogate.rules").exists()
    config = tmp_path / "etc/gyrogate/gyrogate.toml"
    assert config.read_text() == example_toml()  # every key, documented
    assert config.stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "etc/gyrogate").stat().st_mode & 0o777 == 0o750
    # What an installer runs next, printed, in an order that works.
    steps = [line.strip() for line in out.splitlines() if line.startswith("  ")]
    for step in (
        "systemctl daemon-reload",
        "systemd-sysusers",
        "systemd-tmpfiles --create",
        "udevadm control --reload && udevadm trigger",
        "systemctl enable --now gyrogate",
    ):
        assert step in steps
    assert steps.index("systemd-sysusers") < steps.index("systemctl enable --now gyrogate")


def test_the_installed_example_configuration_is_valid(tmp_path, capsys):
    _install(tmp_path)
    capsys.readouterr()
    assert main(["config", "check", str(tmp_path / "etc/gyrogate/gyrogate.toml")]) == 0
    assert "0 setting(s) differ" in capsys.readouterr().out


def test_existing_configuration_is_kept_on_install_and_uninstall(tmp_path, capsys):
    config = tmp_path / "etc/gyrogate/gyrogate.toml"
    config.parent.mkdir(parents=True)
    config.write_text('[vehicle]\nid = "car-042"\n')
    state = tmp_path / "var/lib/gyrogate/gyrogate.db"
    state.parent.mkdir(parents=True)
    state.write_bytes(b"recording")
    assert _install(tmp_path) == 0
    assert "kept      /etc/gyrogate/gyrogate.toml" in capsys.readouterr().out
    assert config.read_text() == '[vehicle]\nid = "car-042"\n'
    assert main(["install-service", "--root", str(tmp_path), "--uninstall"]) == 0
    out = capsys.readouterr().out
    assert config.read_text() == '[vehicle]\nid = "car-042"\n'
    assert state.read_bytes() == b"recording"
    assert "systemctl disable --now gyrogate" in out


def test_uninstall_removes_exactly_what_install_put(tmp_path, capsys):
    before = set(tmp_path.rglob("*"))
    _install(tmp_path, "--fleet")
    main(["install-service", "--root", str(tmp_path), "--uninstall"])
    out = capsys.readouterr().out
    left = {p for p in tmp_path.rglob("*") if p.is_file()} - before
    assert {p.relative_to(tmp_path).as_posix() for p in left} == {
        "etc/gyrogate/gyrogate.toml",
        "etc/gyrogate/fleet.toml",
    }
    assert "disable --now gyrogate gyrogate-fleet" in out


def test_prefix_usr_uses_the_distribution_folders(tmp_path, capsys):
    assert _install(tmp_path, "--prefix", "/usr") == 0
    assert (tmp_path / "usr/lib/systemd/system/gyrogate.service").exists()
    assert (tmp_path / "usr/lib/sysusers.d/gyrogate.conf").exists()
    assert (tmp_path / "usr/lib/udev/rules.d/90-gyrogate.rules").exists()
    assert (tmp_path / "etc/gyrogate/gyrogate.toml").exists()
    main(["install-service", "--root", str(tmp_path), "--prefix", "/usr", "--uninstall"])
    assert not (tmp_path / "usr/lib/systemd/system/gyrogate.service").exists()


def test_default_executable_is_this_installations(tmp_path, capsys):
    exe = installed_executable()
    assert exe.is_absolute() and exe.name == "gyrogate"
    assert exe.parent == Path(sys.executable).parent
    main(["install-service", "--root", str(tmp_path)])
    unit = (tmp_path / "etc/systemd/system/gyrogate.service").read_text()
    assert f"ExecStart={exe} run" in unit


def test_bad_paths_are_usage_errors(tmp_path, capsys):
    assert main(["install-service", "--root", "relative/dir"]) == 2
    assert main(["install-service", "--root", str(tmp_path), "--exec", "/opt/my dir/gyrogate"]) == 2
    assert "whitespace" in capsys.readouterr().err


def test_every_shipped_file_is_package_data():
    names = {p.source for p in layout("/", fleet=True)}
    for name in names:
        assert (ROOT / "systemd" / name).is_file(), name
    from gyrogate.systemd import data_file

    for name in names:
        assert data_file(name).is_file(), name


@pytest.mark.slow
def test_the_wheel_carries_the_units(tmp_path):
    import subprocess

    subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--outdir", str(tmp_path), str(ROOT)],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("gyrogate-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for source in {p.source for p in layout("/", fleet=True)}:
        assert f"gyrogate/systemd/{source}" in names, source
