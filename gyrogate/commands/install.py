"""`gyrogate install-service`: put the units, sysusers.d, tmpfiles.d, udev rules and the
example configuration in place; `--uninstall` removes them again.

The files come from the package (gyrogate.systemd), so a wheel installed on the board or a
venv under /opt carries them. ExecStart= of the units is pointed at the gyrogate executable of
the running installation. An existing /etc/gyrogate/gyrogate.toml is never overwritten, and
neither the configuration nor the recordings are removed by --uninstall. No systemctl is run:
the commands that activate the files are printed, for the installer (or a package script).

The shipped unit admits the default configuration's devices and IP on localhost only; a
drop-in (gyrogate.service.d/50-devices.conf) written from the configuration in place admits
the devices it names instead, and any address when the uplink or the gpsd output needs other
hosts. Run install-service again after changing a device or the uplink.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from gyrogate.errors import UsageError

GATEWAY_UNIT = "gyrogate.service"
FLEET_UNIT = "gyrogate-fleet.service"
CONFIG = Path("/etc/gyrogate/gyrogate.toml")
# Where the fleet server's configuration was, in /etc/gyrogate, whose mode keeps it out.
OLD_FLEET_CONFIG = Path("/etc/gyrogate/fleet.toml")
# Machine-local (it follows this machine's configuration), so in /etc whatever the prefix.
DEVICES_DROPIN = Path("/etc/systemd/system") / f"{GATEWAY_UNIT}.d" / "50-devices.conf"
# The gateway's secret settings and the credential each is read from by default: the unit
# loads credential NAME from /etc/credstore/gyrogate.NAME.
CREDENTIALS = {
    "uplink.mqtt.password": "mqtt-password",
    "uplink.http.token": "http-token",
    "uplink.modem.password": "modem-password",
}


@dataclass(frozen=True)
class Placement:
    """One shipped file and where it goes (absolute on the target system)."""

    source: str
    target: Path
    mode: int = 0o644
    keep_existing: bool = False  # the installer's own file, never overwritten or removed


def layout(prefix: str = "/", fleet: bool = False) -> list[Placement]:
    """Where each file goes. prefix "/": the administrator's folders (/etc/systemd/system,
    /etc/sysusers.d, /etc/tmpfiles.d, /etc/udev/rules.d); any other prefix (e.g. /usr): the
    distribution's (<prefix>/lib/systemd/system, <prefix>/lib/sysusers.d, ...). The
    configuration always goes to /etc/gyrogate."""
    base = Path(prefix)
    lib = Path("/etc") if base == Path("/") else base / "lib"
    units = lib / "systemd" / "system"
    out = [
        Placement(GATEWAY_UNIT, units / GATEWAY_UNIT),
        Placement("sysusers.conf", lib / "sysusers.d" / "gyrogate.conf"),
        Placement("tmpfiles.conf", lib / "tmpfiles.d" / "gyrogate.conf"),
        Placement("90-gyrogate.rules", lib / "udev" / "rules.d" / "90-gyrogate.rules"),
        Placement("gyrogate.example.toml", Path("/etc/gyrogate/gyrogate.example.toml"), 0o640),
        Placement(
            "gyrogate.example.toml", Path("/etc/gyrogate/gyrogate.toml"), 0o640, keep_existing=True
        ),
    ]
    if fleet:
        out += [
            Placement(FLEET_UNIT, units / FLEET_UNIT),
            Placement("tmpfiles-fleet.conf", lib / "tmpfiles.d" / "gyrogate-fleet.conf"),
            # The fleet server's own configuration format, not the car's.
            Placement(
                "fleet.example.toml",
                Path("/etc/gyrogate-fleet/fleet.toml"),
                0o640,
                keep_existing=True,
            ),
        ]
    return out


def installed_executable() -> Path:
    """The gyrogate script of this installation: beside the interpreter (a venv, or the
    system's /usr/bin), else the command this process was started as."""
    beside = Path(sys.executable).parent / "gyrogate"
    if beside.is_file() and os.access(beside, os.X_OK):
        return beside.absolute()
    started = Path(sys.argv[0])
    if started.name == "gyrogate" and started.is_file():
        return started.absolute()
    raise UsageError("cannot find the gyrogate executable of this installation; pass --exec PATH")


def render_unit(text: str, executable: Path) -> str:
    """The unit with ExecStart= running `executable` (keeping its arguments)."""
    if re.search(r"\s", str(executable)):
        raise UsageError(
            f"executable path {executable} contains whitespace; systemd needs it quoted"
        )
    out, n = re.subn(r"^ExecStart=\S+", f"ExecStart={executable}", text, flags=re.M)
    if n != 1:
        raise UsageError("the shipped unit has no single ExecStart= line")
    return out


def _is_loopback(host: str | None) -> bool:
    if not host or host == "localhost":
        return host == "localhost"
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def remote_hosts(settings: Any) -> list[str]:
    """The hosts other than this one that the service sends to: the fleet over a direct
    uplink, a gpsd output on a wider address, the heading datagrams' target. Through the
    modem the uplink's IP never leaves the process (the bridge is on localhost)."""
    hosts: list[str] = []
    up = settings.uplink
    if up.enabled and up.transport == "direct":
        if up.protocol == "mqtt":
            hosts.append(up.mqtt.host)
        for url in (up.http.url, up.http.traccar_url):
            if url:
                hosts.append(urlsplit(url).hostname or url)
    if settings.gpsd.enabled:
        hosts.append(settings.gpsd.host)
        if settings.gpsd.hdt_udp:
            hosts.append(settings.gpsd.hdt_udp.rpartition(":")[0])
    return [h for h in hosts if not _is_loopback(h)]


def device_paths(settings: Any) -> list[str]:
    """The device nodes the configuration names, in the order the service opens them."""
    paths = [f"/dev/spidev{settings.imu.spi_bus}.{settings.imu.spi_device}", settings.gps.port]
    if settings.uplink.enabled and settings.uplink.transport == "modem":
        paths.append(settings.uplink.modem.port)
    if settings.daemon.data_ready_chip:
        paths.append(settings.daemon.data_ready_chip)
    return list(dict.fromkeys(paths))


def devices_dropin(settings: Any, source: Path) -> str:
    """The drop-in that narrows the unit to this configuration's devices and network."""
    lines = [
        f"# Written by `gyrogate install-service` from {source}: the devices and the network",
        "# that configuration uses. Run install-service again after changing them.",
        "[Service]",
        "DeviceAllow=",
        *(f"DeviceAllow={path} rw" for path in device_paths(settings)),
    ]
    remote = remote_hosts(settings)
    if remote:
        lines += [f"# Other hosts: {', '.join(sorted(set(remote)))}.", "IPAddressAllow=any"]
    return "\n".join(lines) + "\n"


def _configuration(root: Path) -> tuple[Any, Path]:
    """The settings install-service derives the drop-in from: the configuration in place,
    else the example it is about to install (the defaults)."""
    from gyrogate.app.config import GatewaySettings
    from gyrogate.settings import load_settings_file

    path = _under(root, CONFIG)
    if not path.exists():
        return GatewaySettings(), CONFIG
    return load_settings_file(GatewaySettings, path), CONFIG


def _write(dest: Path, text: str, mode: int) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".tmp")
    tmp.write_text(text)
    tmp.chmod(mode)
    os.replace(tmp, dest)


def _read_shipped(name: str) -> str:
    from gyrogate.systemd import data_file

    return data_file(name).read_text()


def _under(root: Path, target: Path) -> Path:
    return root / target.relative_to("/")


# Each configuration folder and the group of the service that reads it.
CONFIG_GROUPS = {Path("/etc/gyrogate"): "gyrogate", Path("/etc/gyrogate-fleet"): "gyrogate-fleet"}


def _fix_group(path: Path, group: str) -> None:
    # On the board (as root) the configuration belongs to root:<service group>, readable by
    # the service only; elsewhere (a --root staging tree, tests) ownership is left alone.
    # Before systemd-sysusers has made the group, tmpfiles' z lines do it afterwards.
    if os.geteuid() != 0:
        return
    import grp

    try:
        gid = grp.getgrnam(group).gr_gid
    except KeyError:
        return
    os.chown(path, 0, gid)


def install(
    root: Path, prefix: str, executable: Path, *, fleet: bool = False
) -> list[tuple[str, Path]]:
    """Write the files under `root`; returns (what was done, target path) per file. A
    configuration in place that does not load is an error before anything is written."""
    settings, source = _configuration(root)
    done = []
    for p in layout(prefix, fleet):
        dest = _under(root, p.target)
        if p.keep_existing and dest.exists():
            done.append(("kept", p.target))
            continue
        text = _read_shipped(p.source)
        if p.source.endswith(".service"):
            text = render_unit(text, executable)
        _write(dest, text, p.mode)
        group = CONFIG_GROUPS.get(p.target.parent)
        if group:
            dest.parent.chmod(0o750)
            if root == Path("/"):
                _fix_group(dest.parent, group)
                _fix_group(dest, group)
        done.append(("created" if p.keep_existing else "installed", p.target))
    _write(_under(root, DEVICES_DROPIN), devices_dropin(settings, source), 0o644)
    done.append(("installed", DEVICES_DROPIN))
    return done


def uninstall(root: Path, prefix: str) -> list[tuple[str, Path]]:
    """Remove what install() puts in place, except the configuration (and never the state)."""
    done = []
    for p in layout(prefix, fleet=True):
        dest = _under(root, p.target)
        if p.keep_existing:
            if dest.exists():
                done.append(("kept", p.target))
            continue
        if dest.exists():
            dest.unlink()
            done.append(("removed", p.target))
    dropin = _under(root, DEVICES_DROPIN)
    if dropin.exists():
        dropin.unlink()
        done.append(("removed", DEVICES_DROPIN))
        if not any(dropin.parent.iterdir()):
            dropin.parent.rmdir()
    return done


def next_steps(fleet: bool, uninstalling: bool) -> list[str]:
    if uninstalling:
        units = f"gyrogate{' gyrogate-fleet' if fleet else ''}"
        return [
            f"systemctl disable --now {units}",
            "systemctl daemon-reload",
            "udevadm control --reload",
        ]
    steps = [
        "systemd-sysusers",
        "systemd-tmpfiles --create",
        "udevadm control --reload && udevadm trigger",
        "install -d -m 0700 /etc/credstore",
        "systemctl daemon-reload",
        "gyrogate check --config /etc/gyrogate/gyrogate.toml",
        "systemctl enable --now gyrogate",
    ]
    if fleet:
        steps.append("systemctl enable --now gyrogate-fleet")
    return steps


def secrets_help() -> list[str]:
    """How each secret setting reaches the service: a systemd credential by default."""
    out = [
        "secrets (systemd credentials: root-only files that the service reads but cannot rewrite):"
    ]
    for key, name in CREDENTIALS.items():
        out.append(f'  {key} = "credential:{name}"  <- /etc/credstore/gyrogate.{name} (0600 root)')
    return out


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "install-service",
        help="install (or --uninstall) the systemd units, udev rules and example configuration",
        description="Put gyrogate.service, sysusers.d, tmpfiles.d, udev rules and the example "
        "configuration in place, ExecStart pointing at this installation's gyrogate. An "
        "existing /etc/gyrogate/gyrogate.toml is kept. Prints the commands to run next.",
    )
    p.add_argument("--prefix", default="/", help="/ (default): /etc/...; /usr: /usr/lib/...")
    p.add_argument("--root", default="/", help="install into this tree (a staging root, an image)")
    p.add_argument(
        "--exec",
        dest="executable",
        default=None,
        help="gyrogate path for ExecStart= (default: this installation's)",
    )
    p.add_argument("--fleet", action="store_true", help="also the fleet server's unit")
    p.add_argument("--uninstall", action="store_true", help="remove what install put in place")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    root = Path(args.root)
    if not root.is_absolute() or not Path(args.prefix).is_absolute():
        raise UsageError("--root and --prefix must be absolute paths")
    try:
        if args.uninstall:
            done = uninstall(root, args.prefix)
            fleet = any(t.name == FLEET_UNIT for what, t in done if what == "removed")
        else:
            exe = Path(args.executable) if args.executable else installed_executable()
            if not exe.is_absolute():
                raise UsageError(f"--exec {exe}: must be an absolute path")
            if exe.parts[1:2] in (("home",), ("root",)):
                print(
                    f"warning: {exe} is under /{exe.parts[1]}, which the unit hides "
                    "(ProtectHome=yes): install into a venv under /opt",
                    file=sys.stderr,
                )
            done = install(root, args.prefix, exe, fleet=args.fleet)
            fleet = args.fleet
            if fleet and _under(root, OLD_FLEET_CONFIG).exists():
                print(
                    f"warning: {OLD_FLEET_CONFIG} is no longer read: the fleet server's "
                    "configuration is /etc/gyrogate-fleet/fleet.toml (move it there)",
                    file=sys.stderr,
                )
    except PermissionError as exc:
        raise UsageError(
            f"{exc.filename}: permission denied (run as root, or use --root)"
        ) from None
    for what, target in done:
        print(f"{what:9} {target}")
    where = "" if root == Path("/") else f" (inside {root})"
    print(f"next{where}:")
    for step in next_steps(fleet, args.uninstall):
        print(f"  {step}")
    if not args.uninstall:
        for line in secrets_help():
            print(line)
    return 0
