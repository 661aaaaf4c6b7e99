"""`gyrogate status`: what a running daemon publishes in its status.json."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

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
    parser.add_argument("--json", action="store_true", help="print the status JSON as is")
    parser.set_defaults(func=_status)


def _num(v: Any, fmt: str = ".1f", unit: str = "") -> str:
    return "-" if v is None else f"{v:{fmt}}{unit}"


def format_status(s: dict[str, Any], now_unix_s: float | None = None) -> str:
    """A human-readable summary of a status object."""
    now = time.time() if now_unix_s is None else now_unix_s
    a, e, g, st = s.get("acquisition", {}), s.get("estimate", {}), s.get("gps", {}), s["storage"]
    sensor = s.get("sensor", {})
    age = now - s.get("updated_unix_s", now)
    bias = e.get("bias_dps") or [None] * 3
    fix = g.get("last_fix") or {}
    lines = [
        f"gyrogate {s.get('mode')} pid {s.get('pid')}: {s.get('devices')}"
        + (f"  (status {age:.0f} s old)" if age > 5 else ""),
        f"  uptime {_num(s.get('uptime_s'), '.0f', ' s')}, ready {s.get('ready')}",
        f"  acquisition {_num(a.get('rate_hz'), '.1f')} Hz of {a.get('target_rate_hz')} Hz,"
        f" missed {a.get('missed', 0)} ({_num(100 * a.get('missed_fraction', 0), '.2f')} %),"
        f" late {a.get('late', 0)}, repeated {a.get('repeated', 0)},"
        f" jitter p50 {_num(a.get('jitter_p50_ms'), '.3f')} ms"
        f" p99 {_num(a.get('jitter_p99_ms'), '.3f')} ms",
        f"  heading {_num(e.get('heading_deg'), '.1f', ' deg')}"
        f" +- {_num(e.get('heading_sigma_deg'), '.1f', ' deg')} ({e.get('method')}),"
        f" bias {', '.join(_num(b, '.3f') for b in bias)} deg/s",
        f"  sensor {sensor.get('state')} {sensor.get('detail') or ''}"
        f" (outages {sensor.get('outages', 0)}, re-probes {sensor.get('reprobes', 0)})",
        f"  gps {g.get('state')}, fixes {g.get('fixes', 0)} ({g.get('valid_fixes', 0)} valid),"
        f" last {_num(fix.get('lat_deg'), '.5f')} {_num(fix.get('lon_deg'), '.5f')}"
        f" {_num(fix.get('speed_mps'), '.1f', ' m/s')}",
        f"  storage {_num((st.get('used_bytes') or 0) / 1e6, '.1f', ' MB')} used,"
        f" last block {st.get('last_seq')}, backlog {st.get('backlog_blocks', 0)} blocks,"
        f" evicted {st.get('blocks_evicted', 0)}, full events {st.get('full_events', 0)}",
        f"  outbox backlog {s.get('outbox', {}).get('backlog', 0)} records",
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
            + (f", pump {json.dumps(pump, sort_keys=True)[:120]}" if pump else "")
            + (f", error {up['error']}" if up.get("error") else "")
        )
    gpsd = s.get("gpsd") or {}
    if gpsd.get("enabled"):
        lines.append(f"  gpsd on {gpsd.get('host')}:{gpsd.get('port')}")
    if st.get("last_error"):
        lines.append(f"  storage error: {st['last_error']}")
    for err in s.get("errors", [])[-5:]:
        lines.append(f"  error: {err.get('error')}")
    return "\n".join(lines)


def _status(args: argparse.Namespace) -> int:
    from gyrogate.daemon.status import STATUS_NAME, default_run_dir, read_status

    run_dir = Path(args.data_dir or args.run_dir or default_run_dir())
    try:
        s = read_status(run_dir)
    except FileNotFoundError:
        raise UsageError(f"no daemon status in {run_dir} ({STATUS_NAME} not found)") from None
    except json.JSONDecodeError as exc:
        raise UsageError(f"{run_dir / STATUS_NAME}: not JSON ({exc})") from None
    if args.json:
        print(json.dumps(s, sort_keys=True))
    else:
        print(format_status(s))
    return 0
