"""`gyrogate edr`: the event data recorder's frozen windows: list them, export one."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gyrogate.errors import UsageError

DEFAULT_DB = "/var/lib/gyrogate/gyrogate.db"


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "edr",
        help="the event data recorder: list the frozen crash windows, export one",
        description="The windows of raw blocks the daemon froze around a crash (an impact "
        "beyond [edr] trigger_g), kept in <db>.edr.sqlite beside the database until the "
        "fleet acknowledges them. Read-only: a running daemon may keep recording.",
        epilog="docs/edr.md has what is frozen, when, and the summary's fields.",
    )
    where = argparse.ArgumentParser(add_help=False)
    where.add_argument(
        "--db",
        default=DEFAULT_DB,
        help="the daemon's database (its EDR file is <db>.edr.sqlite) or the EDR file "
        f"itself (default {DEFAULT_DB})",
    )
    what = parser.add_subparsers(dest="edr_command", metavar="list|export", required=True)
    what.add_parser(
        "list",
        parents=[where],
        help="id, trigger time, kind, peak g, max delta-v, state, upload progress, blocks "
        "found corrupt (sent as gaps), ack",
    )
    export = what.add_parser(
        "export",
        parents=[where],
        help="one window as imu.csv (the columns of `gyrogate export`), summary.json and "
        "delta_v.png",
    )
    export.add_argument("id", type=int, help="the window's id (from `gyrogate edr list`)")
    export.add_argument("--out", required=True, help="directory to write the files to")
    parser.set_defaults(func=_edr)


def _open(db: str):
    from gyrogate.storage.edr import EDR_SUFFIX, EdrStore, edr_path

    path = Path(db) if db.endswith(EDR_SUFFIX) else edr_path(db)
    try:
        return EdrStore.open(path, read_only=True)
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None


def _edr(args: argparse.Namespace) -> int:
    store = _open(args.db)
    try:
        if args.edr_command == "list":
            return _list(store)
        return _export(store, args.id, Path(args.out))
    finally:
        store.close()


def _list(store) -> int:
    import sqlite3

    from gyrogate.event_rules import utc_text
    from gyrogate.storage.edr_upload import window_progress

    windows = store.windows()
    conn = sqlite3.connect(f"file:{store.path}?mode=ro", uri=True)
    try:
        upload = window_progress(conn)
    finally:
        conn.close()
    print(f"{len(windows)} windows in {store.path}")
    if windows:
        head = f"{'id':>4}  {'trigger (UTC)':<24} {'kind':<8} {'peak g':>7} {'max dv m/s':>10}"
        print(f"{head}  {'state':<11} {'uploaded':<12} {'corrupt':>7}  acknowledged")
    for w in windows:
        dv = ((w.summary or {}).get("max_delta_v") or {}).get("resultant_mps")
        peak = (w.event or {}).get("peak_g", w.trigger_g)
        up = upload.get(w.id)
        # summary sent, then raw chunks accepted by the broker out of the window's total
        sent = (
            "-"
            if up is None
            else (f"{up['chunks_sent']}/{up['chunks']}" if up["summary_sent"] else "0/-")
        )
        print(
            f"{w.id:>4}  {utc_text(w.trigger_t_unix_s):<24} {w.kind:<8} {peak:7.2f} "
            f"{'-' if dv is None else f'{dv:.2f}':>10}  {w.state:<11} {sent:<12} "
            f"{'-' if up is None else up['blocks_corrupt']:>7}  "
            f"{'yes' if w.acknowledged else 'no'}"
        )
    return 0


def _export(store, edr_id: int, out: Path) -> int:
    import json

    from gyrogate.csvio import write_imu_csv

    try:
        summary = store.summary(edr_id)
        imu = store.imu(edr_id)
    except KeyError:
        raise UsageError(f"no window {edr_id} in {store.path}") from None
    except ValueError as exc:  # a block failing its checksum
        print(f"gyrogate edr: {exc}", file=sys.stderr)
        return 1
    out.mkdir(parents=True, exist_ok=True)
    write_imu_csv(out / "imu.csv", imu)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    wrote = ["imu.csv", "summary.json"]
    try:
        plot_delta_v(summary, out / "delta_v.png")
        wrote.append("delta_v.png")
    except ModuleNotFoundError as exc:
        note = f"{exc.name} is not installed (pip install 'gyrogate[report]')"
        print(f"gyrogate edr: no delta_v.png: {note}", file=sys.stderr)
    print(f"window {edr_id}: {len(imu)} samples; wrote {', '.join(wrote)} to {out}")
    return 0


def plot_delta_v(summary: dict, path: Path) -> None:
    """Longitudinal, lateral and resultant delta-v against the time from the trigger."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    dv = summary.get("delta_v") or {"t_s": [], "longitudinal_mps": [], "lateral_mps": []}
    t = np.asarray(dv["t_s"], dtype=float)
    lon = np.asarray(dv["longitudinal_mps"], dtype=float)
    lat = np.asarray(dv["lateral_mps"], dtype=float)
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    ax.plot(t, lon, label="longitudinal (forward +)")
    ax.plot(t, lat, label="lateral (right +)")
    ax.plot(t, np.hypot(lon, lat), "k:", label="resultant")
    m = summary.get("max_delta_v")
    if m:
        label = f"max {m['resultant_mps']:.2f} m/s at {m['resultant_t_s'] * 1000:.0f} ms"
        ax.plot([m["resultant_t_s"]], [m["resultant_mps"]], "ro", label=label)
    ax.axvline(0.0, color="grey", lw=0.8)
    trig = summary.get("trigger", {})
    ax.set_title(f"EDR window {summary.get('edr_id')}: {trig.get('t', '')}")
    ax.set_xlabel("time from the trigger (s)")
    ax.set_ylabel("delta-v (m/s)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
