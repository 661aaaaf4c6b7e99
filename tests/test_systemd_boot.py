"""gyrogate.service under a real systemd: a Debian root booted with systemd as PID 1 in a
container (systemd-nspawn --boot), the project installed in it from wheels built here,
`gyrogate install-service --fleet`, and the daemon on the emulators through a drop-in that
changes ExecStart= only (the sandbox stays the shipped one). Then what the unit promises:
READY within the start timeout, the STATUS= line, SIGHUP applying a changed setting, the
watchdog killing a stopped acquisition and systemd restarting it, an orderly stop within
TimeoutStopSec with the recording intact, the MQTT password delivered as a credential the
service cannot rewrite, structured fields in the journal, SCHED_FIFO without a capability,
and the fleet unit ingesting the gateway's records. Also .ci/install-packages on the bare
root.

Root, systemd-nspawn, debootstrap and nsenter are needed. The Debian root (a minute or two
to make) and the dependency wheels are kept under build/ (or $GYROGATE_TEST_CACHE), keyed on
their package lists; the container runs on a tmpfs overlay of the root (--volatile=overlay),
so the cached tree is never modified.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "build"
# Where the Debian root and the dependency wheels are kept between runs: build/ of the tree,
# or a folder that outlives the checkout (CI sets one, so a fresh clone boots in a minute).
CACHE = Path(os.environ.get("GYROGATE_TEST_CACHE") or BUILD)
SUITE = "bookworm"
PACKAGES = ("systemd", "systemd-sysv", "dbus", "python3", "python3-venv")
INSTALL_HINT = "apt-get install -y --no-install-recommends systemd-container debootstrap"
VENV = "/opt/gyrogate"
UNIT = "gyrogate.service"
FLEET_UNIT = "gyrogate-fleet.service"
PASSWORD = "s3cret-boot-test-pw"
# From the shipped unit: how long systemd waits for READY=1, and for the exit after SIGTERM.
UNIT_TEXT = (ROOT / "systemd" / UNIT).read_text()


def _unit_seconds(key: str) -> float:
    value = re.search(rf"^{key}=(\S+)", UNIT_TEXT, re.M).group(1)
    units = {"min": 60.0, "s": 1.0, "ms": 0.001}
    number, unit = re.fullmatch(r"(\d+(?:\.\d+)?)(min|s|ms)?", value).groups()
    return float(number) * units[unit or "s"]


START_TIMEOUT_S = _unit_seconds("TimeoutStartSec")
STOP_TIMEOUT_S = _unit_seconds("TimeoutStopSec")
WATCHDOG_S = _unit_seconds("WatchdogSec")

pytestmark = [
    pytest.mark.slow,
    # The first test also makes the Debian root and the wheels when build/ has none.
    pytest.mark.timeout(1800),
    pytest.mark.skipif(sys.platform != "linux", reason="systemd-nspawn is Linux only"),
    pytest.mark.skipif(
        os.name != "posix" or os.geteuid() != 0,
        reason="booting a container needs root (then: " + INSTALL_HINT + ")",
    ),
    pytest.mark.skipif(
        shutil.which("systemd-nspawn") is None
        or shutil.which("debootstrap") is None
        or shutil.which("nsenter") is None,
        reason="needs systemd-nspawn, debootstrap and nsenter: " + INSTALL_HINT,
    ),
]


def apt_mirror() -> str | None:
    """The Debian mirror this machine's apt uses for the suite (deb822 or one-line form)."""
    sources = Path("/etc/apt")
    files = [sources / "sources.list", *sorted((sources / "sources.list.d").glob("*"))]
    for path in files:
        if not path.is_file():
            continue
        text = path.read_text(errors="replace")
        if path.suffix == ".sources":
            for stanza in re.split(r"\n\s*\n", text):
                fields = dict(re.findall(r"^(\w[\w-]*):\s*(.*)$", stanza, re.M))
                if (
                    SUITE in fields.get("Suites", "").split()
                    and "deb" in fields.get("Types", "").split()
                ):
                    return fields.get("URIs", "").split()[0]
        elif path.suffix == ".list":
            for line in text.splitlines():
                m = re.match(r"deb\s+(?:\[[^]]*\]\s+)?(\S+)\s+(\S+)", line.strip())
                if m and m.group(2) == SUITE:
                    return m.group(1)
    return None


def debian_root() -> Path:
    """A minimal Debian root with systemd and Python, made once and kept under build/."""
    key = hashlib.sha256(f"{SUITE} minbase {','.join(PACKAGES)}".encode()).hexdigest()[:12]
    root = CACHE / f"nspawn-root-{key}"
    if (root / ".complete").exists():
        return root
    mirror = apt_mirror()
    if mirror is None:
        pytest.skip(f"no Debian {SUITE} mirror in /etc/apt/sources.list*")
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    CACHE.mkdir(parents=True, exist_ok=True)
    cmd = ["debootstrap", "--variant=minbase", f"--include={','.join(PACKAGES)}"]
    result = subprocess.run(
        [*cmd, SUITE, str(partial), mirror], capture_output=True, text=True, timeout=1200
    )
    assert result.returncode == 0, f"debootstrap failed:\n{result.stdout[-3000:]}"
    (partial / ".complete").write_text(" ".join(PACKAGES) + "\n")
    shutil.rmtree(root, ignore_errors=True)
    partial.rename(root)
    return root


def _pip(*args: str, timeout: float = 900) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "pip", *args], capture_output=True, text=True, timeout=timeout
    )
    assert result.returncode == 0, f"pip {' '.join(args)}:\n{result.stderr[-3000:]}"


def wheels(into: Path) -> Path:
    """The project's wheel (built now) and its runtime dependencies' with the fleet
    server's (kept under build/, keyed on the dependency list) in one folder for `pip
    install --no-index`."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = project["dependencies"] + project["optional-dependencies"]["fleet"]
    key = hashlib.sha256("\n".join(deps).encode()).hexdigest()[:12]
    cache = CACHE / f"nspawn-wheels-{key}"
    if not (cache / ".complete").exists():
        shutil.rmtree(cache, ignore_errors=True)
        _pip("wheel", "--quiet", "-w", str(cache), *deps)
        (cache / ".complete").write_text("\n".join(deps) + "\n")
    into.mkdir(parents=True, exist_ok=True)
    # setuptools builds in build/lib of the tree: a module deleted since the last build
    # would otherwise still be in the wheel.
    for scratch in (BUILD / "lib", *BUILD.glob("bdist.*")):
        shutil.rmtree(scratch, ignore_errors=True)
    _pip("wheel", "--quiet", "--no-deps", "-w", str(into), str(ROOT))
    for wheel in cache.glob("*.whl"):
        shutil.copy2(wheel, into / wheel.name)
    return into


def free_port() -> int:
    # The container shares this machine's network: a port free here is free there.
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def next_steps(out: str) -> list[str]:
    """The commands install-service prints under "next:"."""
    lines = out.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("next"))
    steps = []
    for line in lines[start + 1 :]:
        if not line.startswith("  "):
            break
        steps.append(line.strip())
    return steps


def wait_for(what: str, probe: Callable[[], object], timeout: float, every: float = 0.5):
    """probe() until it returns something true; fail naming `what` and the last value."""
    deadline = time.monotonic() + timeout
    last: object = None
    while time.monotonic() < deadline:
        last = probe()
        if last:
            return last
        time.sleep(every)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what} (last: {last!r})")


def _powered_off_with_us() -> None:
    # Should this process die without its finally (SIGKILL, a CI time limit), the kernel
    # sends nspawn SIGTERM, which powers the container off: no booted system is left behind.
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)


# The environment of commands run inside: none of this side's (its venv, its pip settings).
INSIDE_ENV = {"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "LANG": "C.UTF-8", "SYSTEMD_PAGER": ""}


class Container:
    """A booted container: systemd-nspawn's process on this side, commands run inside
    through nsenter into the namespaces of the container's PID 1."""

    def __init__(self, root: Path, binds: dict[Path, str], log: Path) -> None:
        self.log = log
        self.operator_token = ""  # an API token of the fleet's operator, once made
        cmd = ["systemd-nspawn", "--register=no", "--keep-unit", "--quiet", "-D", str(root)]
        cmd += ["--volatile=overlay", "--console=read-only", "--boot"]
        cmd[1:1] = [f"--bind-ro={host}:{inside}" for host, inside in binds.items()]
        self._log_fh = log.open("wb")
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=self._log_fh,
            stderr=subprocess.STDOUT,
            preexec_fn=_powered_off_with_us,
        )
        self.leader = 0

    def console(self) -> str:
        return self.log.read_text(errors="replace")[-4000:]

    def find_leader(self, timeout: float = 60) -> int:
        """The container's PID 1 as this side numbers it: a descendant of nspawn whose
        innermost PID is 1."""

        def probe() -> int:
            if self.proc.poll() is not None:
                pytest.fail(f"systemd-nspawn exited {self.proc.returncode}:\n{self.console()}")
            todo, seen = [self.proc.pid], set()
            while todo:
                pid = todo.pop()
                seen.add(pid)
                with contextlib.suppress(OSError):
                    status = Path(f"/proc/{pid}/status").read_text()
                    nspid = re.search(r"^NSpid:\s+(.*)$", status, re.M).group(1).split()
                    if pid != self.proc.pid and nspid[-1] == "1" and len(nspid) > 1:
                        return pid
                    for task in Path(f"/proc/{pid}/task").iterdir():
                        kids = (task / "children").read_text().split()
                        todo += [int(k) for k in kids if int(k) not in seen]
            return 0

        self.leader = wait_for("the container's PID 1", probe, timeout)
        return self.leader

    def run(
        self, *cmd: str, timeout: float = 120, check: bool = True, input: str | None = None
    ) -> subprocess.CompletedProcess:
        full = ["nsenter", f"--target={self.leader}", "--mount", "--uts", "--ipc", "--net"]
        full += ["--pid", "--root", "--wd", "--", *cmd]
        result = subprocess.run(
            full, capture_output=True, text=True, timeout=timeout, env=INSIDE_ENV, input=input
        )
        if check:
            assert result.returncode == 0, (
                f"{' '.join(cmd)} exited {result.returncode}:\n{result.stdout[-3000:]}"
                f"\n{result.stderr[-3000:]}"
            )
        return result

    def sh(self, script: str, **kw) -> subprocess.CompletedProcess:
        return self.run("/bin/sh", "-euc", script, **kw)

    def write(self, path: str, text: str, mode: str = "0644") -> None:
        self.run("install", "-D", "-m", mode, "/dev/stdin", path, input=text)

    def show(self, *props: str, unit: str = UNIT) -> dict[str, str]:
        """Unit properties; one listed on several lines (DeviceAllow=) as those lines."""
        out = self.run("systemctl", "show", unit, *(f"-p{p}" for p in props)).stdout
        found: dict[str, list[str]] = {}
        for line in out.splitlines():
            key, sep, value = line.partition("=")
            if sep:
                found.setdefault(key, []).append(value)
        return {key: "\n".join(values) for key, values in found.items()}

    def stop(self) -> None:
        """Power the container off (nspawn turns SIGTERM into an orderly shutdown), then
        SIGKILL if it is still there."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)
        self._log_fh.close()


# The broker is this machine's, shared with other tests: topics and the fleet's
# subscription group of this run alone.
RUN_TAG = f"boot-{os.getpid()}-{int(time.time())}"
TOPICS = f"gyrogate-{RUN_TAG}/v1"

SIM_CONFIG = """\
[vehicle]
id = "{vehicle}"

[log]
level = "info"

[daemon]
status_interval_s = 0.5

[uplink]
enabled = true
transport = "direct"

[uplink.mqtt]
host = "127.0.0.1"
port = 1883
username = "car-boot"
password = "credential:mqtt-password"
topic_prefix = "{topics}"
"""

FLEET_STATE = "/var/lib/gyrogate-fleet"  # the fleet unit's StateDirectory and working folder
FLEET_DB = f"{FLEET_STATE}/fleet.db"

FLEET_CONFIG = """\
[fleet]
db_url = "fleet.db"
mqtt = "127.0.0.1:1883"
group = "{tag}"
client_id = "{tag}"
topic_prefix = "{topics}"
http = "127.0.0.1:{port}"
workers = 1
"""

SIM_DROPIN = f"""\
# The emulators instead of the car's devices: only the command changes.
[Service]
ExecStart=
ExecStart={VENV}/bin/gyrogate run --sim paper10 --sim-config /etc/gyrogate/gyrogate.toml \
--data-dir /var/lib/gyrogate --run-dir /run/gyrogate --quiet
"""


@pytest.fixture(scope="module")
def box(tmp_path_factory) -> Iterator[Container]:
    root = debian_root()
    work = tmp_path_factory.mktemp("boot")
    wheel_dir = wheels(work / "wheels")
    container = Container(root, {wheel_dir: "/wheels"}, work / "console.log")
    try:
        container.find_leader()

        def booted() -> bool:
            # "degraded": booted, with some unit failed (one a container cannot run).
            state = container.run("systemctl", "is-system-running", check=False).stdout
            return state.strip() in ("running", "degraded")

        wait_for("the container's systemd to finish booting", booted, timeout=120, every=1)
        container.run("python3", "-m", "venv", VENV)
        container.run(
            f"{VENV}/bin/pip",
            "install",
            "--quiet",
            "--no-index",
            "--find-links",
            "/wheels",
            "gyrogate[fleet]",
            timeout=600,
        )
        # The configuration and the secret first, as an administrator would: install-service
        # keeps an existing configuration and derives the unit's devices and network from it.
        # Written root-only: tmpfiles' z line is what must give it to the service's group.
        container.write(
            "/etc/gyrogate/gyrogate.toml",
            SIM_CONFIG.format(vehicle="car-boot-1", topics=TOPICS),
            "0600",
        )
        container.sh(
            "install -d -m 0700 /etc/credstore && umask 077 && "
            f"printf %s '{PASSWORD}' > /etc/credstore/gyrogate.mqtt-password"
        )
        out = container.run(f"{VENV}/bin/gyrogate", "install-service", "--fleet").stdout
        for step in next_steps(out):
            if step.startswith(("udevadm", "gyrogate check", "systemctl enable")):
                continue  # no udev in a container; the sim drop-in comes first
            container.sh(step)
        container.write(f"/etc/systemd/system/{UNIT}.d/50-sim.conf", SIM_DROPIN)
        container.write(
            "/etc/gyrogate-fleet/fleet.toml",
            FLEET_CONFIG.format(tag=RUN_TAG, topics=TOPICS, port=free_port()),
            "0600",
        )
        container.run("systemd-tmpfiles", "--create")
        # The fleet takes records of registered vehicles only, and its API answers operators
        # only: register the run's two vehicle ids and an operator as the fleet's own user,
        # so the database is the service's from the start.
        container.run("install", "-d", "-o", "gyrogate-fleet", "-m", "0750", FLEET_STATE)
        as_fleet = ["runuser", "-u", "gyrogate-fleet", "--", f"{VENV}/bin/gyrogate", "fleet"]
        for vehicle in ("car-boot-1", "car-boot-2"):
            container.run(*as_fleet, "add-vehicle", vehicle, "--db", FLEET_DB)
        container.run(
            *as_fleet, "add-operator", "boot", "--db", FLEET_DB, input="boot-operator-pw\n"
        )
        token = container.run(*as_fleet, "add-operator-token", "boot", "--db", FLEET_DB)
        container.operator_token = token.stdout.strip().splitlines()[-1]
        container.run("systemctl", "daemon-reload")
        container.run("systemctl", "start", "--no-block", UNIT, FLEET_UNIT)
        yield container
    finally:
        container.stop()


def journal(box: Container, lines: int = 40) -> str:
    return box.run("journalctl", "-u", UNIT, "-n", str(lines), "--no-pager", check=False).stdout


def wait_active(box: Container, timeout: float = START_TIMEOUT_S) -> dict[str, str]:
    def probe():
        s = box.show("ActiveState", "SubState", "MainPID", "NRestarts", "StatusText")
        if s["ActiveState"] == "failed":
            pytest.fail(f"{UNIT} failed:\n{journal(box)}")
        if s["ActiveState"] == "inactive":  # an earlier test stopped it
            box.run("systemctl", "start", "--no-block", UNIT)
        return s if s["ActiveState"] == "active" and s["SubState"] == "running" else None

    return wait_for(f"{UNIT} to report READY", probe, timeout)


def status_json(box: Container) -> dict:
    return json.loads(box.run("cat", "/run/gyrogate/status.json").stdout)


def test_ready_within_the_start_timeout_with_a_status_line(box):
    state = wait_active(box)
    assert int(state["MainPID"]) > 0

    def status_text():
        text = box.show("StatusText")["StatusText"]
        return text if " Hz, missed " in text and "imu " in text else None

    text = wait_for("a STATUS= line with the sample rate", status_text, 60)
    assert "backlog" in text
    # install-service's drop-in: this configuration's devices only, and no host but this.
    sandbox = box.show("DeviceAllow", "IPAddressAllow", "IPAddressDeny")
    assert "/dev/ttyAMA0" in sandbox["DeviceAllow"], sandbox
    assert "ttyUSB" not in sandbox["DeviceAllow"], sandbox
    assert "127.0.0.0/8" in sandbox["IPAddressAllow"], sandbox
    # The service runs as its own user, with no capability left.
    status = box.run("cat", f"/proc/{state['MainPID']}/status").stdout
    uid = box.run("id", "-u", "gyrogate").stdout.strip()
    assert re.search(rf"^Uid:\s+{uid}\s", status, re.M), status
    assert re.search(r"^CapEff:\s+0+$", status, re.M), status


def test_reload_applies_a_changed_setting(box):
    wait_active(box)
    wait_for(
        "status.json",
        lambda: box.run("test", "-s", "/run/gyrogate/status.json", check=False).returncode == 0,
        60,
    )
    assert status_json(box)["vehicle"] == "car-boot-1"
    pid = box.show("MainPID")["MainPID"]
    box.write(
        "/etc/gyrogate/gyrogate.toml",
        SIM_CONFIG.format(vehicle="car-boot-2", topics=TOPICS),
        "0600",
    )
    box.run("systemd-tmpfiles", "--create")  # the group again, as after any edit as root
    reload = box.run("systemctl", "reload", UNIT, check=False)
    assert reload.returncode == 0, reload.stderr + journal(box)
    wait_for(
        "the reloaded vehicle id in status.json",
        lambda: status_json(box).get("vehicle") == "car-boot-2",
        30,
    )
    assert box.show("MainPID")["MainPID"] == pid  # the same process: a reload, no restart


def test_the_credential_reaches_the_service_which_cannot_rewrite_it(box):
    state = wait_active(box)
    pid = state["MainPID"]
    environ = box.run("cat", f"/proc/{pid}/environ").stdout.split("\0")
    creds = next(e.split("=", 1)[1] for e in environ if e.startswith("CREDENTIALS_DIRECTORY="))
    # What the service sees, in its own mount namespace and as its own user.
    uid, gid = (box.run("id", flag, "gyrogate").stdout.strip() for flag in ("-u", "-g"))
    inside = ["nsenter", f"--target={pid}", "--mount", f"--setuid={uid}", f"--setgid={gid}"]
    seen = box.run(*inside, "cat", f"{creds}/mqtt-password").stdout
    assert seen == PASSWORD
    for target in (f"{creds}/mqtt-password", "/etc/credstore/gyrogate.mqtt-password"):
        rewrite = box.run(*inside, "sh", "-c", f"echo x > {target}", check=False)
        assert rewrite.returncode != 0, f"the service could rewrite {target}"
    # The configuration names the credential; the password itself is nowhere in the log.
    journal = box.run("journalctl", "-u", UNIT, "--no-pager", "-o", "json").stdout
    assert PASSWORD not in journal


def test_the_journal_has_the_daemons_structured_fields(box):
    wait_active(box)

    def entries():
        out = box.run("journalctl", "-u", UNIT, "-o", "json", "--no-pager", "-n", "200").stdout
        rows = [json.loads(line) for line in out.splitlines() if line.strip()]
        return [r for r in rows if "GYROGATE_EVENT" in r] or None

    rows = wait_for("journal entries with the daemon's fields", entries, 60)
    events = {r["GYROGATE_EVENT"] for r in rows}
    assert any(e.startswith("daemon.") for e in events), events
    assert all("PRIORITY" in r for r in rows)


def test_a_stopped_acquisition_is_killed_by_the_watchdog_and_restarted(box):
    state = wait_active(box)
    restarts = int(state["NRestarts"])
    pid = state["MainPID"]
    box.sh(f"kill -STOP {pid}")
    # The watchdog fires WatchdogSec after the last ping, then RestartSec: a new main process.
    bound = WATCHDOG_S + STOP_TIMEOUT_S + START_TIMEOUT_S

    def restarted():
        s = box.show("NRestarts", "MainPID", "ActiveState", "SubState")
        if int(s["NRestarts"]) > restarts and s["SubState"] == "running":
            return s
        return None

    after = wait_for("the watchdog to restart the service", restarted, bound)
    assert after["MainPID"] != pid
    # systemd's own words: the restart came from the watchdog, not from an exit.
    journal = box.run("journalctl", "-u", UNIT, "--no-pager", "-o", "cat").stdout
    assert "Watchdog timeout" in journal, journal[-2000:]


def test_the_acquisition_thread_gets_sched_fifo_without_a_capability(box):
    state = wait_active(box)
    pid = state["MainPID"]

    def journal_event(name: str) -> list[dict]:
        out = box.run("journalctl", "-u", UNIT, "-o", "json", f"GYROGATE_EVENT={name}").stdout
        return [json.loads(line) for line in out.splitlines() if line.strip()]

    outcome = wait_for(
        "the acquisition thread's scheduling outcome in the journal",
        lambda: (
            journal_event("realtime_scheduling") or journal_event("realtime_scheduling_unavailable")
        ),
        60,
    )
    limits = box.run("cat", f"/proc/{pid}/limits").stdout
    rtprio = re.search(r"^Max realtime priority\s+(\S+)\s+(\S+)", limits, re.M).groups()
    if outcome[-1]["GYROGATE_EVENT"] == "realtime_scheduling_unavailable":
        reason = outcome[-1].get("GYROGATE_REASON")
        # Two things outside the unit can refuse it: a container manager that keeps the
        # hard RLIMIT_RTPRIO below the unit's (systemd cannot raise it without
        # CAP_SYS_RESOURCE), and RT group scheduling (CONFIG_RT_GROUP_SCHED), under which a
        # cgroup without a real-time budget refuses SCHED_FIFO to every process.
        if rtprio != ("20", "20"):
            pytest.skip(f"RLIMIT_RTPRIO is {rtprio} here, not the unit's 20: {reason}")
        if Path("/sys/fs/cgroup/cpu/cpu.rt_runtime_us").exists():
            pytest.skip(f"RT group scheduling on this kernel: {reason}")
        pytest.fail(f"no SCHED_FIFO with RLIMIT_RTPRIO {rtprio}: {outcome[-1]}")
    # stat(5): field 40 is rt_priority, 41 the policy (1: SCHED_FIFO).
    fifo = []
    for task in box.run("ls", f"/proc/{pid}/task").stdout.split():
        stat = box.run("cat", f"/proc/{pid}/task/{task}/stat", check=False).stdout
        fields = stat.rpartition(")")[2].split()
        if fields and fields[41 - 3] == "1":
            fifo.append(int(fields[40 - 3]))
    assert fifo == [20], fifo


def record_counts(box: Container) -> tuple[str, int, int]:
    """integrity_check, blocks and heading records of the gateway's database, read-only."""
    out = box.run(
        f"{VENV}/bin/python",
        "-c",
        "import sqlite3, sys; c = sqlite3.connect(f'file:{sys.argv[1]}?mode=ro', uri=True); "
        "print(c.execute('pragma integrity_check').fetchone()[0]); "
        "print(*(c.execute(f'select count(*) from {t}').fetchone()[0] "
        "for t in ('blocks', 'headings')))",
        "/var/lib/gyrogate/gyrogate.db",
        check=False,
    ).stdout.split()
    return (out[0], int(out[1]), int(out[2])) if len(out) == 3 else ("unreadable", 0, 0)


def test_stop_ends_it_within_the_stop_timeout_with_the_records_safe(box):
    wait_active(box)

    def with_headings():
        counts = record_counts(box)
        return counts if counts[2] > 0 else None

    before = wait_for("the first heading records in the database", with_headings, 120, every=1)
    started = time.monotonic()
    box.run("systemctl", "stop", UNIT, timeout=STOP_TIMEOUT_S + 60)
    took = time.monotonic() - started
    s = box.show("ActiveState", "Result", "ExecMainStatus")
    assert s["ActiveState"] == "inactive", s
    assert s["Result"] == "success", s  # exited by itself, not SIGKILLed at the timeout
    assert took < STOP_TIMEOUT_S + 5, took
    integrity, blocks, headings = record_counts(box)
    assert integrity == "ok"
    # Everything committed before the stop is still there, and the partial block with it.
    assert blocks >= before[1] and headings >= before[2], (before, blocks, headings)


def test_ci_installs_missing_packages_once_and_starts_no_daemon():
    # .ci/install-packages on a bare Debian root (the cached one, on a tmpfs overlay; its
    # apt has the mirror debootstrap used), with gpsd alone: its package enables
    # gpsd.socket, which on a host booted with systemd listens on port 2947.
    script = (
        "CI=true CI_PACKAGES=gpsd /ci/install-packages </dev/null\n"
        "echo '--- again'\n"
        "CI=true CI_PACKAGES=gpsd /ci/install-packages </dev/null\n"
        "echo '--- after'\n"
        "test ! -e /usr/sbin/policy-rc.d && echo policy-removed\n"
        "test -x /usr/sbin/gpsd && echo gpsd-installed\n"
        "test ! -e /etc/systemd/system/sockets.target.wants/gpsd.socket && echo socket-off\n"
        "for c in /proc/[0-9]*/comm; do cat $c; done 2>/dev/null | grep -x gpsd"
        " && echo GPSD-RUNNING || true\n"
    )
    cmd = ["systemd-nspawn", "--register=no", "--keep-unit", "--quiet", "-D", str(debian_root())]
    cmd += ["--volatile=overlay", f"--bind-ro={ROOT / '.ci'}:/ci", "/bin/bash", "-euc", script]
    result = subprocess.run(
        cmd, capture_output=True, text=True, timeout=900, stdin=subprocess.DEVNULL
    )
    out = result.stdout
    assert result.returncode == 0, out[-3000:] + result.stderr[-3000:]
    first, _, rest = out.partition("--- again")
    again, _, after = rest.partition("--- after")
    assert "installing gpsd" in first
    assert "all present" in again and "Get:" not in again  # a re-run asks apt nothing
    assert "policy-removed" in after and "gpsd-installed" in after
    assert "socket-off" in after
    assert "GPSD-RUNNING" not in after


def test_each_service_user_reads_its_own_configuration_only(box):
    # After install-service --fleet, sysusers and tmpfiles: /etc/gyrogate is the gateway's
    # group's, /etc/gyrogate-fleet the fleet server's.
    def reads(user: str, path: str) -> bool:
        cmd = ["setpriv", f"--reuid={user}", f"--regid={user}", "--init-groups", "cat", path]
        return box.run(*cmd, check=False).returncode == 0

    assert reads("gyrogate", "/etc/gyrogate/gyrogate.toml")
    assert reads("gyrogate-fleet", "/etc/gyrogate-fleet/fleet.toml")
    assert not reads("gyrogate-fleet", "/etc/gyrogate/gyrogate.toml")
    assert not reads("gyrogate", "/etc/gyrogate-fleet/fleet.toml")
    assert not reads("nobody", "/etc/gyrogate/gyrogate.toml")


def test_the_fleet_server_ingests_the_gateways_records(box):
    # Both units as shipped, sandboxed, in one booted system: the gateway publishes through
    # the broker, the fleet server stores and serves what it heard.
    import urllib.request

    wait_active(box)
    config = box.run("cat", "/etc/gyrogate-fleet/fleet.toml").stdout
    port = int(re.search(r'^http = "127.0.0.1:(\d+)"', config, re.M).group(1))

    def fleet_active():
        s = box.show("ActiveState", "SubState", unit=FLEET_UNIT)
        if s["ActiveState"] == "failed":
            out = box.run("journalctl", "-u", FLEET_UNIT, "-n", "40", "--no-pager").stdout
            pytest.fail(f"{FLEET_UNIT} failed:\n{out}")
        return s["SubState"] == "running"

    wait_for(f"{FLEET_UNIT} to run", fleet_active, 120)

    def vehicles():
        try:
            url = f"http://127.0.0.1:{port}/api/v1/vehicles"
            auth = {"Authorization": f"Bearer {box.operator_token}"}
            with urllib.request.urlopen(urllib.request.Request(url, headers=auth), timeout=10) as r:
                found = {v["vehicle"]: v for v in json.load(r)}
        except OSError:
            return None
        return found if {"car-boot-1", "car-boot-2"} & set(found) else None

    found = wait_for("the gateway's vehicle in the fleet's API", vehicles, 180, every=2)
    assert set(found) <= {"car-boot-1", "car-boot-2"}, found  # nothing but this run's
