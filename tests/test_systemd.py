"""The shipped units: sandboxing score, offline verification, and the directives the gateway
cannot work without (its devices, the network, SCHED_FIFO, notify and the watchdog)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "systemd"
ANALYZE = shutil.which("systemd-analyze") or (
    "/usr/bin/systemd-analyze" if Path("/usr/bin/systemd-analyze").exists() else None
)
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze is not installed: the exposure score is not checked"
)
# `systemd-analyze security` of the shipped units; the gateway scores 1.5, the fleet 1.1.
MAX_EXPOSURE = 1.5


def directives(path: Path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def exposure(unit: Path) -> float:
    result = subprocess.run(
        [ANALYZE, "security", "--offline=yes", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", result.stdout)
    assert match, f"no score in the output: {result.stdout[-500:]}{result.stderr}"
    return float(match.group(1))


@needs_analyze
@pytest.mark.parametrize("name", ["gyrogate.service", "gyrogate-fleet.service"])
def test_exposure_is_at_most_one_and_a_half(name):
    score = exposure(UNITS / name)
    assert score <= MAX_EXPOSURE, f"{name}: exposure {score} > {MAX_EXPOSURE}"


@needs_analyze
def test_a_weakened_unit_scores_worse(tmp_path):
    # The scoring really reads the sandboxing: drop it and the score rises above the bound.
    text = (UNITS / "gyrogate.service").read_text()
    kept = [
        line
        for line in text.splitlines()
        if not line.startswith(("Protect", "Private", "SystemCall", "Restrict", "Capability"))
    ]
    weak = tmp_path / "gyrogate.service"
    weak.write_text("\n".join(kept) + "\n")
    assert exposure(weak) > MAX_EXPOSURE


def verify_problems(tmp_path: Path, name: str, extra: str = "") -> list[str]:
    """What `systemd-analyze verify` says about the unit's own syntax (ExecStart pointed at an
    executable that exists here, since verify checks it)."""
    exe = Path(sys.executable).with_name("gyrogate")
    if not exe.exists():
        exe = Path(sys.executable)
    text = (UNITS / name).read_text()
    text = re.sub(r"^ExecStart=\S+", f"ExecStart={exe}", text, flags=re.M)
    text = text.replace("[Service]\n", f"[Service]\n{extra}", 1)
    unit = tmp_path / name
    unit.write_text(text)
    result = subprocess.run(
        [ANALYZE, "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=60
    )
    # Offline, verify may still complain about the host (no such user, missing targets);
    # what counts is a complaint about this unit's own lines.
    words = ("Unknown key", "Unknown section", "Failed to parse", "Invalid", "bad-setting")
    return [
        line
        for line in result.stderr.splitlines()
        if name in line and any(w.lower() in line.lower() for w in words)
    ]


@needs_analyze
@pytest.mark.parametrize("name", ["gyrogate.service", "gyrogate-fleet.service"])
def test_units_verify_offline(tmp_path, name):
    assert verify_problems(tmp_path, name) == []


@needs_analyze
def test_verify_catches_a_misspelt_directive(tmp_path):
    assert verify_problems(tmp_path, "gyrogate.service", extra="ProtectSytem=strict\n")


def test_gateway_unit_keeps_what_the_service_needs():
    d = directives(UNITS / "gyrogate.service")
    assert d["Type"] == ["notify"]
    assert d["WatchdogSec"] and d["WatchdogSec"][0] != "0"
    assert d["Restart"] == ["always"]
    assert d["User"] == ["gyrogate"]
    assert "DynamicUser" not in d
    # The default configuration's devices by path, not whole classes of them.
    assert d["DeviceAllow"] == ["/dev/spidev0.0 rw", "/dev/ttyAMA0 rw", "/dev/ttyUSB0 rw"]
    assert d["DevicePolicy"] == ["closed"]
    assert d.get("PrivateDevices", ["no"]) == ["no"]  # PrivateDevices would hide them
    families = " ".join(d["RestrictAddressFamilies"]).split()
    assert {"AF_INET", "AF_INET6", "AF_UNIX"} <= set(families)
    # The modem's sockets are its own: the service's IP traffic stays on localhost.
    assert "PrivateNetwork" not in d
    assert d["IPAddressDeny"] == ["any"] and d["IPAddressAllow"] == ["localhost"]
    assert "RestrictRealtime" not in d  # SCHED_FIFO for the acquisition thread
    assert int(d["LimitRTPRIO"][0]) >= 20  # daemon.realtime_priority's default
    # RLIMIT_RTPRIO alone gives an unprivileged process SCHED_FIFO: no capability at all.
    assert d["AmbientCapabilities"] == [""] and d["CapabilityBoundingSet"] == [""]
    # sched_setscheduler is in @resources: the filter must not take it away.
    assert not any("@resources" in f for f in d["SystemCallFilter"] if f.startswith("~"))
    groups = d["SupplementaryGroups"][0].split()
    assert {"spi", "dialout", "gpio"} <= set(groups)
    for key in ("RuntimeDirectory", "StateDirectory", "ConfigurationDirectory"):
        assert d[key] == ["gyrogate"], key
    assert d["UMask"] == ["0027"]
    assert d["ProtectSystem"] == ["strict"]


def test_udev_rules_give_the_service_groups_their_devices():
    rules = (UNITS / "90-gyrogate.rules").read_text()
    groups = directives(UNITS / "gyrogate.service")["SupplementaryGroups"][0].split()
    for kernel, group in (
        ("spidev*", "spi"),
        ("ttyAMA0", "dialout"),
        ("ttyS[0-9]*", "dialout"),
        ("ttyUSB[0-9]*", "dialout"),
        ("gpiochip*", "gpio"),
    ):
        line = next(x for x in rules.splitlines() if f'KERNEL=="{kernel}"' in x)
        assert f'GROUP="{group}"' in line and 'MODE="0660"' in line
        assert group in groups


def test_sysusers_creates_the_user_in_the_device_groups():
    lines = [x.split() for x in (UNITS / "sysusers.conf").read_text().splitlines()]
    lines = [x for x in lines if x and not x[0].startswith("#")]
    assert any(x[:2] == ["u", "gyrogate"] for x in lines)
    members = {x[2] for x in lines if x[:2] == ["m", "gyrogate"]}
    assert members == {"spi", "dialout", "gpio"}
    users = {x[1] for x in lines if x[0] == "u"}
    assert "gyrogate-fleet" in users
    fleet = directives(UNITS / "gyrogate-fleet.service")
    assert fleet["User"][0] in users


_MDWE_CHILD = """
import ctypes, mmap, sys
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
    sys.exit(77)
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    sys.exit(78)  # the restriction is not in force: the test would prove nothing
except OSError:
    pass
import numpy as np
a = np.random.default_rng(0).normal(size=(50, 50))
assert np.allclose(np.linalg.inv(a) @ a, np.eye(50), atol=1e-8)
import gyrogate.estimator.api, gyrogate.fleet.app, gyrogate.uplink.service  # noqa: F401
from gyrogate.cli import main
sys.exit(main(["check", "--sim"]))
"""


def test_the_gateway_runs_without_writable_executable_memory():
    # MemoryDenyWriteExecute= is the seccomp form of the kernel's PR_SET_MDWE (Linux >= 6.3):
    # numpy, the estimator, the fleet app and a whole `check --sim` must work under it.
    result = subprocess.run(
        [sys.executable, "-c", _MDWE_CHILD], capture_output=True, text=True, timeout=120
    )
    if result.returncode == 77:
        pytest.skip("this kernel has no PR_SET_MDWE (Linux < 6.3)")
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]


def _expand(group: str) -> set[str]:
    out = subprocess.run(
        [ANALYZE, "syscall-filter", group], capture_output=True, text=True, timeout=30
    ).stdout
    names: set[str] = set()
    for line in out.splitlines()[1:]:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        names |= _expand(line) if line.startswith("@") else {line}
    return names


def allowed_syscalls(unit: Path) -> set[str]:
    """The allow list of the unit's SystemCallFilter= lines (an allow list, then ~ lines)."""
    allowed: set[str] = set()
    for value in directives(unit)["SystemCallFilter"]:
        deny = value.startswith("~")
        for item in value.lstrip("~").split():
            names = _expand(item) if item.startswith("@") else {item}
            allowed = allowed - names if deny else allowed | names
    return allowed


@needs_analyze
@pytest.mark.slow
@pytest.mark.skipif(shutil.which("strace") is None, reason="strace is not installed")
def test_the_daemon_uses_only_system_calls_the_filter_allows(tmp_path):
    # The daemon on the emulators for 20 simulated seconds, as an unprivileged user when
    # this runs as root (SQLite fchowns its journal only as root), under strace -c.
    import tempfile

    exe = Path(sys.executable).with_name("gyrogate")
    data = Path(tempfile.mkdtemp(prefix="gyrogate-seccomp-"))
    prefix: list[str] = []
    if os.geteuid() == 0 and shutil.which("setpriv"):
        os.chown(data, 65534, 65534)
        data.chmod(0o755)
        prefix = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]
    counts = tmp_path / "strace.txt"
    cmd = ["strace", "-f", "-qq", "-c", "-o", str(counts), *prefix, str(exe), "run"]
    cmd += ["--sim", "paper10", "--data-dir", str(data), "--speed", "5", "--duration", "20"]
    try:
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    finally:
        shutil.rmtree(data, ignore_errors=True)
    assert result.returncode == 0, result.stderr[-2000:]
    used = {
        line.split()[-1]
        for line in counts.read_text().splitlines()[2:]
        if line.strip() and not line.startswith("-") and line.split()[-1] != "total"
    }
    # setpriv's own calls before it executes gyrogate (dropping to the user) are not the
    # daemon's: systemd does that part itself.
    setpriv_calls = {"setgroups", "setresuid", "setresgid", "capset"}
    used -= setpriv_calls if prefix else set()
    assert len(used) > 30, used  # strace really counted
    assert used - allowed_syscalls(UNITS / "gyrogate.service") == set()


@needs_analyze
def test_the_filter_keeps_what_the_daemon_calls_and_drops_the_dangerous():
    allowed = allowed_syscalls(UNITS / "gyrogate.service")
    # SCHED_FIFO, serial ports and spidev (ioctl), sockets, the event loop, SQLite's locks.
    for name in ("sched_setscheduler", "ioctl", "socket", "connect", "epoll_wait", "fcntl"):
        assert name in allowed, name
    for name in ("mount", "ptrace", "init_module", "reboot", "settimeofday", "setuid", "iopl"):
        assert name not in allowed, name


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="no systemd-sysusers")
def test_sysusers_and_tmpfiles_apply_to_a_fresh_root(tmp_path):
    (tmp_path / "etc").mkdir()
    sysusers = subprocess.run(
        ["systemd-sysusers", f"--root={tmp_path}", str(UNITS / "sysusers.conf")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert sysusers.returncode == 0, sysusers.stderr
    passwd = {line.split(":")[0]: line.split(":") for line in (tmp_path / "etc/passwd").open()}
    assert passwd["gyrogate"][5] == "/var/lib/gyrogate"
    assert "gyrogate-fleet" in passwd
    groups = {
        line.split(":")[0]: line.strip().split(":") for line in (tmp_path / "etc/group").open()
    }
    for group in ("spi", "gpio", "dialout"):
        assert "gyrogate" in groups[group][3].split(","), group
    if shutil.which("systemd-tmpfiles") is None or os.geteuid() != 0:
        return  # tmpfiles chowns: only root can apply it
    tmpfiles = subprocess.run(
        ["systemd-tmpfiles", f"--root={tmp_path}", "--create", str(UNITS / "tmpfiles.conf")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert tmpfiles.returncode == 0, tmpfiles.stderr
    for folder in ("etc/gyrogate", "etc/gyrogate/secrets", "var/lib/gyrogate"):
        assert (tmp_path / folder).stat().st_mode & 0o777 == 0o750, folder
