"""`gyrogate status`: what a running daemon publishes in its status.json.

The file outlives the daemon (a crash, a stop, a reboot of a persistent run dir), so the
status says first whether the process that wrote it is still there: a stopped daemon's last
status reads "not running", never "ready True".
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

from gyrogate.daemon.status import heading_text
from gyrogate.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "status",
        help="what the running daemon is doing",
        description="Read the daemon's status.json (run dir: $RUNTIME_DIRECTORY or "
        "/run/gyrogate; `run --sim` writes it in its data directory).",
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--data-dir", help="the data directory of a `run --sim` daemon")
    where.add_argument("--run-dir", help="the daemon's run directory")
    parser.add_argument(
        "--json",
        action="store_true",
        help="print the status JSON as the daemon wrote it, plus `running` (true or false)",
    )
    parser.set_defaults(func=_status)


def _num(v: Any, fmt: str = ".1f", unit: str = "") -> str:
    return "-" if v is None else f"{v:{fmt}}{unit}"


def daemon_running(s: dict[str, Any]) -> bool:
    """Whether the process that wrote status `s` is still alive (a gyrogate process: its pid
    may have been reused since)."""
    pid = s.get("pid")
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # alive, another user's (the service user's)
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except FileNotFoundError:
        return False  # gone between the two looks
    except OSError:
        return True  # no /proc to ask: the signal check has to do
    # a zombie's cmdline is empty: it has exited
    return b"gyrogate" in cmdline


def _pump_text(pump: dict[str, Any]) -> str:
    parts = [
        f"acked {pump.get('records_acked', 0)}",
        f"in flight {pump.get('in_flight_records', 0)}",
        f"resent {pump.get('records_resent', 0)}",
        f"parked {pump.get('records_parked', 0)}",
    ]
    if pump.get("last_error"):
        parts.append(f"last error {pump['last_error']}")
    return ", ".join(parts)


def _outbox_text(outbox: dict[str, Any]) -> str:
    text = f"  outbox backlog {outbox.get('backlog', 0)} records"
    # Records the storage could not write yet (a full card, a locked database) wait in memory.
    waiting, lost = outbox.get("records_waiting") or 0, outbox.get("records_lost") or 0
    if waiting or lost:
        text += f", {waiting} waiting to be stored, {lost} lost"
    parked = outbox.get("parked") or 0
    if parked:
        reasons = "; ".join(
            f"{r.get('records')} x {r.get('reason')}" for r in outbox.get("parked_reasons") or []
        )
        text += f", {parked} parked (refused, kept: {reasons})"
    return text


def format_status(
    s: dict[str, Any], now_unix_s: float | None = None, *, running: bool = True
) -> str:
    """A human-readable summary of a status object (running: is its daemon still alive)."""
    now = time.time() if now_unix_s is None else now_unix_s
    a, e, g = s.get("acquisition", {}), s.get("estimate", {}), s.get("gps", {})
    st = s.get("storage", {})
    sensor = s.get("sensor", {})
    age = now - s.get("updated_unix_s", now)
    bias = e.get("bias_dps") or [None] * 3
    fix = g.get("last_fix") or {}
    if running:
        head = f"gyrogate {s.get('mode')} pid {s.get('pid')}: {s.get('devices')}" + (
            f"  (status {age:.0f} s old)" if age > 5 else ""
        )
        state = f"  uptime {_num(s.get('uptime_s'), '.0f', ' s')}, ready {s.get('ready')}"
    else:
        head = (
            f"gyrogate {s.get('mode')}: not running (pid {s.get('pid')} is gone);"
            f" its last status, {age:.0f} s old:"
        )
        state = f"  ran {_num(s.get('uptime_s'), '.0f', ' s')}, stopped"
    lines = [
        head,
        state,
        f"  acquisition {_num(a.get('rate_hz'), '.1f')} Hz of {a.get('target_rate_hz')} Hz,"
        f" missed {a.get('missed', 0)} ({_num(100 * a.get('missed_fraction', 0), '.2f')} %),"
        f" late {a.get('late', 0)}, repeated {a.get('repeated', 0)},"
        f" jitter p50 {_num(a.get('jitter_p50_ms'), '.3f')} ms"
        f" p99 {_num(a.get('jitter_p99_ms'), '.3f')} ms",
        f"  heading {heading_text(e.get('heading_deg'))} deg"
        f" +- {_num(e.get('heading_sigma_deg'), '.1f', ' deg')} ({e.get('method')}),"
        f" bias {', '.join(_num(b, '.3f') for b in bias)} deg/s",
        f"  sensor {sensor.get('state')} {sensor.get('detail') or ''}"
        f" (outages {sensor.get('outages', 0)}, re-probes {sensor.get('reprobes', 0)})",
        f"  gps {g.get('state')}, fixes {g.get('fixes', 0)} ({g.get('valid_fixes', 0)} valid),"
        f" last {_num(fix.get('lat_deg'), '.5f')} {_num(fix.get('lon_deg'), '.5f')}"
        f" {_num(fix.get('speed_mps'), '.1f', ' m/s')}{_gps_input_text(g.get('receiver'))}",
        f"  storage {_num((st.get('used_bytes') or 0) / 1e6, '.1f', ' MB')} used,"
        f" last block {st.get('last_seq')}, backlog {st.get('backlog_blocks', 0)} blocks,"
        f" evicted {st.get('blocks_evicted', 0)}, full events {st.get('full_events', 0)}",
        _outbox_text(s.get("outbox") or {}),
        f"  declination {_num(e.get('declination_deg'), '.2f', ' deg')} ({e.get('source')})",
    ]
    up = s.get("uplink") or {}
    if up.get("enabled"):
        modem = up.get("modem") or {}
        pump = up.get("pump") or {}
        lines.append(
            f"  uplink {up.get('transport')}/{up.get('protocol')},"
            f" {'running' if up.get('running') else 'not running'}"
            + (f", modem {modem.get('state')}" if modem else "")
            + (f", pump {_pump_text(pump)}" if pump else "")
            + (f", error {up['error']}" if up.get("error") else "")
        )
        cmds = (up.get("publisher") or {}).get("commands")
        if cmds:
            lines.append(_commands_text(cmds))
        edr_up = (pump or {}).get("edr") or {}
        if edr_up.get("windows_pending") or edr_up.get("summaries_acked"):
            lines.append(
                f"  edr upload {edr_up.get('windows_pending', 0)} windows pending"
                f" ({edr_up.get('windows_awaiting_ack', 0)} awaiting the fleet's ack),"
                f" chunks sent {edr_up.get('chunks_sent', 0)}/{edr_up.get('chunks_total', 0)}"
                + (f", failed {edr_up['failed']}" if edr_up.get("failed") else "")
                + (
                    f", corrupt blocks {edr_up['blocks_corrupt']} (sent as gaps)"
                    if edr_up.get("blocks_corrupt")
                    else ""
                )
            )
    policy = (s.get("outbox") or {}).get("policy")
    if policy:
        reasons = ", ".join(f"{k} {v}" for k, v in (policy.get("reasons") or {}).items())
        lines.append(
            f"  records policy {policy.get('policy')}: {policy.get('saved', 0)} saved of"
            f" {policy.get('candidates', 0)} candidates" + (f" ({reasons})" if reasons else "")
        )
    mount = e.get("mounting") or {}
    if mount:
        lines.append(_mounting_text(mount))
    ev = s.get("events") or {}
    if ev.get("enabled"):
        lines.append(_events_text(ev))
    gpsd = s.get("gpsd") or {}
    if gpsd.get("enabled"):
        lines.append(f"  gpsd on {gpsd.get('host')}:{gpsd.get('port')}")
    if st.get("last_error"):
        lines.append(f"  storage error: {st['last_error']}")
    for err in s.get("errors", [])[-5:]:
        lines.append(f"  error: {err.get('error')}")
    return "\n".join(lines)


def _mounting_text(m: dict[str, Any]) -> str:
    """The estimator's learned mounting: angles, sigma, learned, changes, a disagreement."""
    text = (
        f"  mounting roll {_num(m.get('roll_deg'))} pitch {_num(m.get('pitch_deg'))}"
        f" yaw {_num(m.get('yaw_deg'))} deg +- {_num(m.get('sigma_deg'), '.1f', ' deg')},"
        f" {'learned' if m.get('learned') else 'learning'}, changes {m.get('changes', 0)}"
    )
    if m.get("given"):
        text += ", checking the configured one"
        if m.get("disagrees"):
            text += f": {_num(m.get('disagree_deg'))} deg off"
    return text


def _events_text(ev: dict[str, Any]) -> str:
    """Driving events by kind and the event data recorder's windows."""
    kinds = ", ".join(f"{k} {n}" for k, n in sorted((ev.get("events") or {}).items()))
    edr = ev.get("edr") or {}
    text = f"  events {kinds or 'none'}, refused by gps {ev.get('events_refused_by_gps', 0)}"
    if edr:
        text += (
            f"; edr windows {edr.get('windows_made', 0)}"
            f" (refused {edr.get('windows_refused', 0)}, write failures"
            f" {edr.get('write_failures', 0)}){', capturing' if edr.get('capturing') else ''}"
        )
    lost = ev.get("events_lost", 0) + ev.get("queue_failures", 0)
    return text + (f", not queued {lost}" if lost else "")


def _commands_text(c: dict) -> str:
    """The fleet's commands to this car (uplink.commands): applied, refused by reason."""
    refused = c.get("refused") or {}
    text = f"  commands {c.get('accepted', 0)} accepted, {sum(refused.values())} refused"
    if refused:
        text += " (" + ", ".join(f"{k} {v}" for k, v in sorted(refused.items())) + ")"
    if c.get("edr_acks"):
        text += f", edr windows acknowledged {c['edr_acks']}"
    if c.get("last_refused"):
        text += f", last refused: {c['last_refused']}"
    if c.get("live_until_unix_s"):
        text += f", live tracking until {_utc_text(c['live_until_unix_s'])}"
    return text


def _utc_text(t_unix_s: float) -> str:
    import datetime

    return datetime.datetime.fromtimestamp(t_unix_s, datetime.UTC).strftime("%H:%M:%S UTC")


def _status(args: argparse.Namespace) -> int:
    from gyrogate.daemon.status import STATUS_NAME, default_run_dir, read_status

    run_dir = Path(args.data_dir or args.run_dir or default_run_dir())
    try:
        s = read_status(run_dir)
    except FileNotFoundError:
        raise UsageError(f"no daemon status in {run_dir} ({STATUS_NAME} not found)") from None
    except json.JSONDecodeError as exc:
        raise UsageError(f"{run_dir / STATUS_NAME}: not JSON ({exc})") from None
    running = daemon_running(s)
    if args.json:
        print(json.dumps({**s, "running": running}, sort_keys=True))
    else:
        print(format_status(s, running=running))
    return 0


# The receiver's counters of input it threw away, as status names them.
_GPS_BAD_INPUT = {
    "bad_checksums": "bad checksums",
    "truncated": "truncated",
    "overlong": "overlong",
    "nonsense": "nonsense",
    "garbage_bytes": "garbage bytes",
    "ubx_bad_checksums": "UBX bad checksums",
    "unsolicited_acks": "unsolicited ACKs",
    "nav_malformed": "malformed NAV",
}


def _gps_input_text(receiver: dict | None) -> str:
    """ ", dropped: 3 bad checksums, ..." when the receiver threw input away, else ""."""
    if not receiver:
        return ""
    parts = [f"{receiver[k]} {name}" for k, name in _GPS_BAD_INPUT.items() if receiver.get(k)]
    return f", dropped: {', '.join(parts)}" if parts else ""
