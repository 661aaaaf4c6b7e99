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
        "etc/gyrogate-fleet/fleet.toml",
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


DROPIN = "etc/systemd/system/gyrogate.service.d/50-devices.conf"


def _dropin(tmp_path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in (tmp_path / DROPIN).read_text().splitlines():
        if line and not line.startswith(("#", "[")):
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def test_the_dropin_admits_the_default_configurations_devices_only(tmp_path, capsys):
    assert _install(tmp_path) == 0
    assert f"installed /{DROPIN}" in capsys.readouterr().out
    d = _dropin(tmp_path)
    # The empty assignment first: the drop-in replaces the unit's list, it does not add.
    assert d["DeviceAllow"] == ["", "/dev/spidev0.0 rw", "/dev/ttyAMA0 rw", "/dev/ttyUSB0 rw"]
    assert "IPAddressAllow" not in d  # the modem carries the uplink: localhost is enough


def test_the_dropin_follows_the_configuration_in_place(tmp_path, capsys):
    config = tmp_path / "etc/gyrogate/gyrogate.toml"
    config.parent.mkdir(parents=True)
    config.write_text(
        '[imu]\nspi_bus = 1\nspi_device = 2\n[gps]\nport = "/dev/ttyS0"\n'
        '[daemon]\ndata_ready_chip = "/dev/gpiochip0"\ndata_ready_line = 17\n'
        '[uplink.modem]\nport = "/dev/ttyACM0"\n'
    )
    assert _install(tmp_path) == 0
    assert _dropin(tmp_path)["DeviceAllow"] == [
        "",
        "/dev/spidev1.2 rw",
        "/dev/ttyS0 rw",
        "/dev/ttyACM0 rw",
        "/dev/gpiochip0 rw",
    ]
    # A direct uplink to the fleet's host: the modem port is not used, other hosts are.
    config.write_text('[uplink]\ntransport = "direct"\n[uplink.mqtt]\nhost = "fleet.example.org"\n')
    assert _install(tmp_path) == 0
    d = _dropin(tmp_path)
    assert d["DeviceAllow"] == ["", "/dev/spidev0.0 rw", "/dev/ttyAMA0 rw"]
    assert d["IPAddressAllow"] == ["any"]
    # ... but a broker on this machine needs no more than localhost.
    config.write_text('[uplink]\ntransport = "direct"\n[uplink.mqtt]\nhost = "127.0.0.1"\n')
    assert _install(tmp_path) == 0
    assert "IPAddressAllow" not in _dropin(tmp_path)


def test_a_configuration_that_does_not_load_writes_nothing(tmp_path, capsys):
    config = tmp_path / "etc/gyrogate/gyrogate.toml"
    config.parent.mkdir(parents=True)
    config.write_text('[gps]\nbaud = "fast"\n')
    assert _install(tmp_path) == 2
    assert "gps.baud" in capsys.readouterr().err
    assert not (tmp_path / "etc/systemd").exists()


def test_the_output_names_the_credentials_the_unit_loads(tmp_path, capsys):
    _install(tmp_path)
    out = capsys.readouterr().out
    unit = (tmp_path / "etc/systemd/system/gyrogate.service").read_text()
    loaded = dict(re.findall(r"^LoadCredential=([^:\s]+):(\S+)$", unit, re.M))
    for name in ("mqtt-password", "http-token", "modem-password"):
        assert loaded[name] == f"gyrogate.{name}"  # searched for in /etc/credstore
        assert f'"credential:{name}"' in out and f"/etc/credstore/gyrogate.{name}" in out
    assert "install -d -m 0700 /etc/credstore" in out


def test_the_fleet_configuration_has_a_folder_of_its_own(tmp_path, capsys):
    old = tmp_path / "etc/gyrogate/fleet.toml"
    old.parent.mkdir(parents=True)
    old.write_text("[fleet]\n")
    assert _install(tmp_path, "--fleet") == 0
    assert "/etc/gyrogate/fleet.toml is no longer read" in capsys.readouterr().err
    fleet = (tmp_path / "etc/systemd/system/gyrogate-fleet.service").read_text()
    assert "--config /etc/gyrogate-fleet/fleet.toml" in fleet
    assert "ConfigurationDirectory=gyrogate-fleet" in fleet
    assert (tmp_path / "etc/gyrogate-fleet/fleet.toml").stat().st_mode & 0o777 == 0o640
    tmpfiles = (tmp_path / "etc/tmpfiles.d/gyrogate-fleet.conf").read_text()
    assert "z /etc/gyrogate-fleet/fleet.toml 0640 root           gyrogate-fleet" in tmpfiles
