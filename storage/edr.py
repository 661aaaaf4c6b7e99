"""The event data recorder: the raw blocks around a crash, frozen in a file of their own.

A crash-grade impact (horizontal acceleration beyond `trigger_g` for `trigger_min_s`) freezes
a window of raw 40-frame blocks, from `pre_s` before the trigger to `post_s` after it:

- `EdrRecorder` (event loop) keeps the last `pre_s` of blocks in a bounded ring. At the
  trigger it hands the ring and the trigger block to the storage thread in one job, which
  writes them in one transaction and commits (WAL with synchronous=FULL: the commit is on
  the card when it returns) before any post-trigger block is written; then each following
  block is one job and one commit, until `post_s` after the trigger. A power cut after the
  trigger therefore keeps the whole pre-trigger window and every post-trigger block
  committed before it.
- `EdrStore` (storage thread only) is the SQLite file `<db>.edr.sqlite` beside the main
  database, so the main store's retention never reaches it. A window stays until the fleet
  acknowledges it (`acknowledge`); only acknowledged windows make room for new ones. Beyond
  `max_windows` unacknowledged windows or `max_bytes`, a new window is refused (counted,
  logged once per refusal with its trigger), never made by deleting one not acknowledged.
- `summarize_window` is the summary in the spirit of 49 CFR Part 563: longitudinal and
  lateral delta-v every `step_s` over the window (the vehicle-frame acceleration less
  gravity, integrated from the trigger), the maximum delta-v and its time, and the speed,
  heading, time and position at the trigger.

The recorder may ask for the sensor's full rate during the post-trigger part: `request_rate`
(a callable the daemon supplies) is called with 819.2 at the trigger and with None when the
capture ends (back to the configured rate). The daemon's switches the acquisition's poll rate
(daemon/sensor.py), so a window holds its pre-trigger part at the configured rate and its
post-trigger part at the sensor's sample rate, every block with its own times.
"""

from __future__ import annotations

import contextlib
import json
import math
import sqlite3
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVarTuple

import numpy as np

from gyrogate.drivers.adis16405.mounting import Mounting
from gyrogate.event_rules import utc_text
from gyrogate.log import get_logger
from gyrogate.records import ImuSeries
from gyrogate.settings import setting
from gyrogate.storage.blockcodec import decode_block, encode_block
from gyrogate.storage.recording import frames_to_imu

log = get_logger("gyrogate.edr")

EDR_SUFFIX = ".edr.sqlite"
SUMMARY_FORMAT = "gyrogate-edr-summary"
SUMMARY_VERSION = 1
FULL_RATE_HZ = 819.2
G0_MPS2 = 9.80665
SATURATION_G = 18.0  # the ADIS16405's accelerometer range
# Samples this long before the trigger, at least, give the gravity estimate of the summary.
_GRAVITY_LEAD_S = 0.05


@dataclass(frozen=True)
class EdrSettings:
    """The event data recorder ([edr] section)."""

    enabled: bool = setting(True, doc="record a window of raw blocks around a crash")
    trigger_g: float = setting(
        4.0,
        unit="g",
        doc="a crash: horizontal acceleration (gravity out) beyond this; a kerb strike "
        "(about 3.5 g) is an impact event but not a crash",
        min=1.0,
        max=18.0,
    )
    trigger_min_s: float = setting(
        0.005,
        unit="s",
        doc="a crash pulse is beyond trigger_g at least this long (a single bad frame never "
        "triggers); the window's time zero is where the pulse rose above the impact edge",
        min=0.0,
        max=0.5,
    )
    pre_s: float = setting(
        5.0, unit="s", doc="raw blocks kept from this long before the trigger", min=0.5, max=30.0
    )
    post_s: float = setting(
        5.0, unit="s", doc="raw blocks kept until this long after the trigger", min=0.5, max=30.0
    )
    max_windows: int = setting(
        16, doc="unacknowledged windows kept; beyond it a new window is refused", min=1
    )
    max_bytes: int = setting(
        64_000_000, unit="bytes", doc="size of the recorder's file beyond which a new window "
        "is refused", min=1_000_000
    )  # fmt: skip
    step_s: float = setting(
        0.01, unit="s", doc="time step of the delta-v series in the summary", min=0.001, max=0.1
    )
    max_delta_v_s: float = setting(
        0.3,
        unit="s",
        doc="the maximum delta-v is sought this long after the trigger (Part 563's 300 ms: "
        "beyond the crash pulse the integral is the driving and the sensor's bias)",
        min=0.05,
        max=30.0,
    )
    upload_blocks_per_chunk: int = setting(
        4,
        doc="raw blocks per upload message (a 240 Hz block is 1.3 kB: 4 are about 1.6 s of "
        "a 27 kbit/s GPRS uplink); a window keeps the chunking its upload began with",
        min=1,
        max=64,
    )
    upload_resend_after_s: float = setting(
        6 * 3600.0,
        unit="s",
        doc="a window the broker has whole but the fleet has not acknowledged after this "
        "long is sent again (the fleet keeps each part once)",
        min=1.0,
    )


def edr_path(db_path: str | Path) -> Path:
    """The recorder's file beside the main database `db_path`."""
    p = Path(db_path)
    return p.with_name(p.name + EDR_SUFFIX)


# --- the summary (pure) -------------------------------------------------------------------


def _median_rate_hz(t_s: np.ndarray) -> float | None:
    """1 / the median spacing of t_s; None for fewer than two distinct times."""
    if len(t_s) < 2:
        return None
    median_s = float(np.median(np.diff(t_s)))
    return 1.0 / median_s if median_s > 0 else None


def summarize_window(
    imu: ImuSeries,
    trigger_t_s: float,
    *,
    step_s: float = 0.01,
    max_delta_v_s: float = 0.3,
    saturation_g: float = SATURATION_G,
    at_trigger: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The summary of a window of vehicle-frame samples (FRD, g; UTC Unix s) around a
    trigger at `trigger_t_s`. Gravity is the median of the samples before the trigger (the
    car's own acceleration averages out, a slope or a parked tilt does not), so the delta-v
    is that of the car; it is zero at the trigger, negative times integrate backwards. The
    maximum delta-v is the largest within max_delta_v_s after the trigger. `saturated`: an
    axis reached saturation_g, so the peak and the delta-v are lower bounds.
    at_trigger: speed, heading, position known at the trigger (copied in)."""
    t = np.asarray(imu.t_s, dtype=float)
    a = np.asarray(imu.accel_g, dtype=float)
    ok = np.isfinite(a).all(axis=1) & np.isfinite(t)
    t, a = t[ok], a[ok]
    out: dict[str, Any] = {
        "format": SUMMARY_FORMAT,
        "v": SUMMARY_VERSION,
        "units": {
            "time": "s (UTC Unix seconds; series: s from the trigger)",
            "acceleration": "g",
            "delta_v": "m/s (longitudinal: forward positive; lateral: right positive)",
            "speed": "m/s",
            "angles": "deg (heading clockwise from true north)",
        },
        "trigger": {"t_unix_s": trigger_t_s, "t": utc_text(trigger_t_s), **(at_trigger or {})},
        "window": {"frames": len(t)},
    }
    if len(t) < 2:
        out["delta_v"] = None
        out["max_delta_v"] = None
        return out
    before = t < trigger_t_s - _GRAVITY_LEAD_S
    gravity = np.median(a[before] if before.sum() >= 10 else a[: max(1, len(a) // 10)], axis=0)
    dyn = a - gravity
    # trapezoids; the integral is taken from the trigger
    inc = 0.5 * (dyn[1:, :2] + dyn[:-1, :2]) * np.diff(t)[:, None] * G0_MPS2
    dv = np.vstack([np.zeros((1, 2)), np.cumsum(inc, axis=0)])
    dv -= np.array([np.interp(trigger_t_s, t, dv[:, 0]), np.interp(trigger_t_s, t, dv[:, 1])])
    rel = t - trigger_t_s
    grid = np.arange(math.ceil(rel[0] / step_s), math.floor(rel[-1] / step_s) + 1) * step_s
    lon = np.interp(grid, rel, dv[:, 0])
    lat = np.interp(grid, rel, dv[:, 1])
    res = np.hypot(lon, lat)
    after = (grid >= 0.0) & (grid <= max_delta_v_s + 1e-9)
    horiz = np.hypot(dyn[:, 0], dyn[:, 1])
    out["window"] = {
        "start_t_unix_s": float(t[0]),
        "end_t_unix_s": float(t[-1]),
        "pre_s": float(trigger_t_s - t[0]),
        "post_s": float(t[-1] - trigger_t_s),
        "frames": len(t),
        # the mean over the window; the two parts' own rates differ when the post-trigger
        # part was polled at the sensor's full rate
        "rate_hz": float((len(t) - 1) / (t[-1] - t[0])) if t[-1] > t[0] else None,
        "pre_rate_hz": _median_rate_hz(t[t < trigger_t_s]),
        "post_rate_hz": _median_rate_hz(t[t >= trigger_t_s]),
    }
    out["gravity_g"] = [float(x) for x in gravity]
    out["saturated"] = bool((np.abs(a) >= saturation_g).any())
    out["peak_g"] = float(horiz.max())
    out["peak_t_s"] = float(rel[int(np.argmax(horiz))])
    if after.any():
        i = int(np.flatnonzero(after)[np.argmax(res[after])])
        il = int(np.flatnonzero(after)[np.argmax(np.abs(lon[after]))])
        ia = int(np.flatnonzero(after)[np.argmax(np.abs(lat[after]))])
        out["max_delta_v"] = {
            "resultant_mps": float(res[i]),
            "resultant_t_s": float(grid[i]),
            "longitudinal_mps": float(lon[il]),
            "longitudinal_t_s": float(grid[il]),
            "lateral_mps": float(lat[ia]),
            "lateral_t_s": float(grid[ia]),
        }
    else:
        out["max_delta_v"] = None
    out["delta_v"] = {
        "step_s": step_s,
        "t_s": [round(float(x), 6) for x in grid],
        "longitudinal_mps": [round(float(x), 4) for x in lon],
        "lateral_mps": [round(float(x), 4) for x in lat],
    }
    return out


# --- the store (storage thread only) ------------------------------------------------------

_SCHEMA = """
CREATE TABLE IF NOT EXISTS edr_window (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    trigger_t_unix_s REAL NOT NULL,
    trigger_g REAL NOT NULL,
    created_unix_s REAL NOT NULL,
    pre_s REAL NOT NULL,
    post_s REAL NOT NULL,
    gyro_range_dps INTEGER NOT NULL,
    mounting TEXT NOT NULL,
    at_trigger TEXT NOT NULL,
    state TEXT NOT NULL,
    pre_frames INTEGER NOT NULL,
    post_frames INTEGER NOT NULL DEFAULT 0,
    bytes INTEGER NOT NULL DEFAULT 0,
    event TEXT,
    summary TEXT,
    acknowledged_unix_s REAL
);
CREATE TABLE IF NOT EXISTS edr_block (
    window_id INTEGER NOT NULL REFERENCES edr_window(id) ON DELETE CASCADE,
    n INTEGER NOT NULL,
    phase TEXT NOT NULL,
    n_frames INTEGER NOT NULL,
    t_first_s REAL NOT NULL,
    t_last_s REAL NOT NULL,
    words BLOB NOT NULL,
    t_s BLOB NOT NULL,
    crc32 INTEGER NOT NULL,
    PRIMARY KEY (window_id, n)
);
"""


@dataclass
class EdrWindow:
    """One frozen window as listed (no blocks). state: capturing (the post-trigger part
    still being written, or cut off by a power loss: `interrupted` after a reopen),
    complete."""

    id: int
    trigger_t_unix_s: float
    trigger_g: float
    state: str
    pre_frames: int
    post_frames: int
    bytes: int
    acknowledged: bool
    event: dict[str, Any] | None
    summary: dict[str, Any] | None
    gyro_range_dps: int
    mounting: list[str]
    at_trigger: dict[str, Any]
    pre_s: float
    post_s: float

    @property
    def kind(self) -> str:
        return str((self.event or {}).get("kind", "impact"))


@dataclass
class EdrStats:
    windows_made: int = 0
    windows_refused: int = 0
    blocks_written: int = 0
    last_refusal: str | None = None
    # writes that failed (a full or failing card): counted here, logged once per window
    write_failures: int = 0
    last_failure: str | None = None


class EdrStore:
    """The recorder's SQLite file. Every method runs on the storage thread (one sqlite3
    connection, used by that thread only); `open` may run anywhere before."""

    def __init__(self, conn: sqlite3.Connection, path: Path, settings: EdrSettings) -> None:
        self._conn = conn
        self.path = path
        self.settings = settings
        self.stats = EdrStats()

    @classmethod
    def open(
        cls, path: str | Path, settings: EdrSettings | None = None, *, read_only: bool = False
    ) -> EdrStore:
        path = Path(path)
        if read_only:
            if not path.exists():
                raise FileNotFoundError(f"no event data recorder file at {path}")
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, check_same_thread=False)
        else:
            conn = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
            conn.execute("PRAGMA journal_mode=WAL")
            # FULL: a commit is fsynced before it returns: what the power-loss rule rests on
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.executescript(_SCHEMA)
            # a capture that was going on when the power went: its blocks are all there is
            conn.execute("UPDATE edr_window SET state='interrupted' WHERE state='capturing'")
        conn.row_factory = sqlite3.Row
        return cls(conn, path, settings or EdrSettings())

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> EdrStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- writing -----------------------------------------------------------------------

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction, committed (and so fsynced) at the end of the block unless
        the block rolled it back itself; rolled back on any error."""
        cur = self._conn
        cur.execute("BEGIN IMMEDIATE")
        try:
            yield cur
            if cur.in_transaction:
                cur.execute("COMMIT")
        except BaseException:
            if cur.in_transaction:
                cur.execute("ROLLBACK")
            raise

    def _room_problem(self, incoming_bytes: int) -> str | None:
        """Why a new window cannot be kept; acknowledged windows, oldest first, are deleted
        to make room for it (never one the fleet does not have)."""
        s = self.settings
        while True:
            (unacked,) = self._conn.execute(
                "SELECT COUNT(*) FROM edr_window WHERE acknowledged_unix_s IS NULL"
            ).fetchone()
            if unacked >= s.max_windows:
                return f"{unacked} unacknowledged windows (max_windows {s.max_windows})"
            (kept,) = self._conn.execute(
                "SELECT COALESCE(SUM(bytes), 0) FROM edr_window"
            ).fetchone()
            if kept + incoming_bytes <= s.max_bytes:
                return None
            oldest = self._conn.execute(
                "SELECT id FROM edr_window WHERE acknowledged_unix_s IS NOT NULL "
                "ORDER BY id LIMIT 1"
            ).fetchone()
            if oldest is None:
                return f"{kept} bytes unacknowledged (max_bytes {s.max_bytes})"
            self._conn.execute("DELETE FROM edr_window WHERE id = ?", (oldest[0],))

    def begin_window(
        self,
        trigger_t_unix_s: float,
        trigger_g: float,
        blocks: Sequence[tuple[np.ndarray, np.ndarray]],
        *,
        gyro_range_dps: int,
        mounting: Sequence[str],
        at_trigger: dict[str, Any] | None = None,
    ) -> int | None:
        """Freeze the pre-trigger window (the ring and the trigger block, raw words and
        times) in one committed transaction; the new window's id, or None when refused."""
        encoded = [encode_block(w, t) for w, t in blocks]
        nbytes = sum(len(e.words) + len(e.t_s) for e in encoded)
        with self._transaction() as cur:
            problem = self._room_problem(nbytes)
            if problem is not None:
                cur.execute("ROLLBACK")
                self.stats.windows_refused += 1
                self.stats.last_refusal = problem
                log.warning(
                    "edr.window_refused",
                    trigger_t_unix_s=trigger_t_unix_s,
                    trigger_g=round(trigger_g, 2),
                    reason=problem,
                    refused=self.stats.windows_refused,
                    note="unacknowledged windows are kept; acknowledge them to make room",
                )
                return None
            edr_id = cur.execute(
                "INSERT INTO edr_window (trigger_t_unix_s, trigger_g, created_unix_s, pre_s, "
                "post_s, gyro_range_dps, mounting, at_trigger, state, pre_frames, bytes) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'capturing', ?, ?)",
                (
                    trigger_t_unix_s,
                    trigger_g,
                    time.time(),
                    self.settings.pre_s,
                    self.settings.post_s,
                    int(gyro_range_dps),
                    json.dumps(list(mounting)),
                    json.dumps(at_trigger or {}),
                    sum(e.n_frames for e in encoded),
                    nbytes,
                ),
            ).lastrowid
            assert edr_id is not None
            for n, e in enumerate(encoded):
                self._insert_block(edr_id, n, "pre", e)
        self.stats.windows_made += 1
        self.stats.blocks_written += len(encoded)
        log.warning(
            "edr.pre_committed",
            edr_id=edr_id,
            trigger_t_unix_s=trigger_t_unix_s,
            trigger_g=round(trigger_g, 2),
            blocks=len(encoded),
        )
        return edr_id

    def _insert_block(self, edr_id: int, n: int, phase: str, e: Any) -> None:
        self._conn.execute(
            "INSERT INTO edr_block VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (edr_id, n, phase, e.n_frames, e.t_first_s, e.t_last_s, e.words, e.t_s, e.crc32),
        )

    def append_post(self, edr_id: int, words: np.ndarray, t_s: np.ndarray) -> None:
        """One post-trigger block, committed."""
        e = encode_block(words, t_s)
        with self._transaction() as cur:
            n = cur.execute(
                "SELECT COALESCE(MAX(n), -1) + 1 FROM edr_block WHERE window_id = ?", (edr_id,)
            ).fetchone()[0]
            self._insert_block(edr_id, n, "post", e)
            cur.execute(
                "UPDATE edr_window SET post_frames = post_frames + ?, bytes = bytes + ? "
                "WHERE id = ?",
                (e.n_frames, len(e.words) + len(e.t_s), edr_id),
            )
        self.stats.blocks_written += 1

    def finish_window(self, edr_id: int) -> dict[str, Any]:
        """The capture is over: the summary is computed from the stored blocks and kept."""
        summary = self.compute_summary(edr_id)
        self._conn.execute(
            "UPDATE edr_window SET state='complete', summary=? WHERE id=?",
            (json.dumps(summary), edr_id),
        )
        log.info(
            "edr.window_complete",
            edr_id=edr_id,
            frames=summary["window"]["frames"],
            max_delta_v_mps=(summary.get("max_delta_v") or {}).get("resultant_mps"),
        )
        return summary

    def set_event(self, edr_id: int, event: dict[str, Any]) -> None:
        """The driving event the detector made of the crash (it comes a few seconds later,
        once it has the GPS fix after it)."""
        self._conn.execute("UPDATE edr_window SET event=? WHERE id=?", (json.dumps(event), edr_id))

    def acknowledge(self, edr_id: int) -> bool:
        """The fleet has the window: it may now make room for a new one. False: no such
        window (or already acknowledged)."""
        cur = self._conn.execute(
            "UPDATE edr_window SET acknowledged_unix_s=? WHERE id=? AND "
            "acknowledged_unix_s IS NULL",
            (time.time(), edr_id),
        )
        return cur.rowcount == 1

    # -- reading -----------------------------------------------------------------------

    def windows(self) -> list[EdrWindow]:
        rows = self._conn.execute("SELECT * FROM edr_window ORDER BY id").fetchall()
        return [self._window(r) for r in rows]

    def window(self, edr_id: int) -> EdrWindow:
        row = self._conn.execute("SELECT * FROM edr_window WHERE id=?", (edr_id,)).fetchone()
        if row is None:
            raise KeyError(edr_id)
        return self._window(row)

    @staticmethod
    def _window(r: sqlite3.Row) -> EdrWindow:
        return EdrWindow(
            id=r["id"],
            trigger_t_unix_s=r["trigger_t_unix_s"],
            trigger_g=r["trigger_g"],
            state=r["state"],
            pre_frames=r["pre_frames"],
            post_frames=r["post_frames"],
            bytes=r["bytes"],
            acknowledged=r["acknowledged_unix_s"] is not None,
            event=json.loads(r["event"]) if r["event"] else None,
            summary=json.loads(r["summary"]) if r["summary"] else None,
            gyro_range_dps=r["gyro_range_dps"],
            mounting=json.loads(r["mounting"]),
            at_trigger=json.loads(r["at_trigger"]),
            pre_s=r["pre_s"],
            post_s=r["post_s"],
        )

    def blocks(self, edr_id: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(phase, words, t_s) of a window's blocks in order; a block failing its checksum
        raises ValueError with the reason."""
        out, missing = self._decoded(edr_id)
        if missing:
            n, reason = missing[0]
            raise ValueError(f"window {edr_id} block {n}: {reason}")
        return out

    def _decoded(
        self, edr_id: int
    ) -> tuple[list[tuple[str, np.ndarray, np.ndarray]], list[tuple[int, str]]]:
        """(phase, words, t_s) of the window's blocks that pass their checksum, in order,
        and (n, reason) of those that do not."""
        rows = self._conn.execute(
            "SELECT n, phase, words, t_s, n_frames, crc32 FROM edr_block WHERE window_id=? "
            "ORDER BY n",
            (edr_id,),
        ).fetchall()
        out, missing = [], []
        for r in rows:
            try:
                w, t = decode_block(r["words"], r["t_s"], r["n_frames"], r["crc32"])
            except ValueError as exc:
                missing.append((int(r["n"]), str(exc)))
                continue
            out.append((r["phase"], w, t))
        return out, missing

    def block_count(self, edr_id: int) -> int:
        (n,) = self._conn.execute(
            "SELECT COUNT(*) FROM edr_block WHERE window_id=?", (edr_id,)
        ).fetchone()
        return int(n)

    def raw_blocks(
        self, edr_id: int, first: int, count: int
    ) -> list[tuple[int, str, int, int, bytes, bytes]]:
        """(n, phase, n_frames, crc32, words, t_s) of `count` blocks from the `first`-th in
        order, the bytes exactly as stored (not decoded, not checked: the upload checks
        each before it sends it, storage.edr_upload)."""
        rows = self._conn.execute(
            "SELECT n, phase, n_frames, crc32, words, t_s FROM edr_block WHERE window_id=? "
            "ORDER BY n LIMIT ? OFFSET ?",
            (edr_id, count, first),
        ).fetchall()
        return [(r[0], r[1], r[2], r[3], bytes(r[4]), bytes(r[5])) for r in rows]

    def imu(self, edr_id: int, *, skip_corrupt: bool = False) -> ImuSeries:
        """A window's samples decoded to the vehicle frame, as the daemon saw them; a block
        failing its checksum raises ValueError, or with skip_corrupt is left out (a gap in
        the times)."""
        return self._imu(edr_id, skip_corrupt)[0]

    def _imu(self, edr_id: int, skip_corrupt: bool) -> tuple[ImuSeries, list[int]]:
        win = self.window(edr_id)
        mounting = Mounting.parse(win.mounting)
        if skip_corrupt:
            blocks, bad = self._decoded(edr_id)
            missing = [n for n, _ in bad]
        else:
            blocks, missing = self.blocks(edr_id), []
        parts = [frames_to_imu(w, t, win.gyro_range_dps, mounting)[0] for _, w, t in blocks]
        if not parts:
            z3 = np.zeros((0, 3))
            return ImuSeries(np.zeros(0), z3, z3.copy(), z3.copy()), missing
        series = ImuSeries(
            np.concatenate([p.t_s for p in parts]),
            np.concatenate([p.gyro_dps for p in parts]),
            np.concatenate([p.accel_g for p in parts]),
            np.concatenate([p.mag_gauss for p in parts]),
        )
        return series, missing

    def compute_summary(self, edr_id: int) -> dict[str, Any]:
        """The summary from the window's blocks. A block failing its checksum (a bad card
        sector) is left out and named in `blocks_missing`: one bad block must not leave the
        window, and the windows queued behind it, without a summary to send."""
        win = self.window(edr_id)
        series, missing = self._imu(edr_id, skip_corrupt=True)
        out = summarize_window(
            series,
            win.trigger_t_unix_s,
            step_s=self.settings.step_s,
            max_delta_v_s=self.settings.max_delta_v_s,
            at_trigger={"trigger_g": win.trigger_g, **win.at_trigger},
        )
        out["edr_id"] = win.id
        if missing:
            out["blocks_missing"] = missing
        return out

    def summary(self, edr_id: int) -> dict[str, Any]:
        """The window's summary (computed now for one cut off by a power loss), with its
        state and the driving event the detector made of it."""
        win = self.window(edr_id)
        out = win.summary if win.summary is not None else self.compute_summary(edr_id)
        out["state"] = win.state
        out["acknowledged"] = win.acknowledged
        out["event"] = win.event
        return out

    def size_bytes(self) -> int:
        return int(
            self._conn.execute("SELECT COALESCE(SUM(bytes), 0) FROM edr_window").fetchone()[0]
        )


# --- the recorder (event loop) ------------------------------------------------------------

_Ts = TypeVarTuple("_Ts")


class RunInStorage(Protocol):
    """Runs fn(*args) on the storage thread, jobs in the order given (a test may call fn at
    once); what it returns (a future, or fn's result) is not read."""

    def __call__(self, fn: Callable[[*_Ts], object], /, *args: *_Ts) -> object: ...


@dataclass
class Capture:
    """One window being recorded around a trigger."""

    trigger_t_s: float
    end_t_s: float
    edr_id: int | None = None  # set on the storage thread by begin_window (None: refused)
    blocks: int = 0
    failed: bool = False


@dataclass
class EdrRecorder:
    """The ring of recent raw blocks and the capture around a trigger. Runs on the event
    loop; every write is a job given to `run_in_storage(fn, *args)` (the storage thread,
    jobs run in order). on_pre_committed(edr_id): called on the storage thread right after
    the pre-trigger window is committed. request_rate(rate_hz or None): see the module."""

    store: EdrStore
    settings: EdrSettings
    gyro_range_dps: int
    mounting: Sequence[str]
    run_in_storage: RunInStorage
    on_pre_committed: Callable[[int], None] | None = None
    request_rate: Callable[[float | None], None] | None = None
    _ring: deque[tuple[np.ndarray, np.ndarray]] = field(default_factory=deque)
    _ring_frames: int = 0
    capture: Capture | None = None
    # the recent captures, for the driving events that come after them
    captures: deque[Capture] = field(default_factory=lambda: deque(maxlen=16))

    @property
    def _max_ring_frames(self) -> int:
        # the bound holds at the sensor's fastest rate, whatever the poll rate
        return math.ceil(self.settings.pre_s * FULL_RATE_HZ) + 8192

    def add_block(
        self,
        words: np.ndarray,
        t_s: np.ndarray,
        trigger: tuple[float, float] | None = None,
        at_trigger: dict[str, Any] | None = None,
    ) -> None:
        """One raw block (words (N, 12) uint16, times (N,) UTC s); trigger: (t, peak_g) of
        a crash that starts in it."""
        t_s = np.asarray(t_s, dtype=float)
        words = np.array(words, dtype=np.uint16, copy=True)
        cap = self.capture
        if cap is not None:
            self.run_in_storage(self._append, cap, words, t_s)
            cap.blocks += 1
            if float(t_s[-1]) >= cap.end_t_s:
                self._end_capture()
            return
        if trigger is not None:
            self._begin(trigger, words, t_s, at_trigger)
            return
        self._ring.append((words, t_s))
        self._ring_frames += len(t_s)
        newest = float(t_s[-1])
        while self._ring and (
            float(self._ring[0][1][-1]) < newest - self.settings.pre_s
            or self._ring_frames > self._max_ring_frames
        ):
            self._ring_frames -= len(self._ring.popleft()[1])

    def _begin(
        self,
        trigger: tuple[float, float],
        words: np.ndarray,
        t_s: np.ndarray,
        at_trigger: dict[str, Any] | None,
    ) -> None:
        t_trig, peak_g = trigger
        blocks = [(w, t) for w, t in self._ring if float(t[-1]) >= t_trig - self.settings.pre_s]
        blocks.append((words, t_s))
        self._ring.clear()
        self._ring_frames = 0
        cap = Capture(t_trig, t_trig + self.settings.post_s)
        self.capture = cap
        self.captures.append(cap)
        log.warning("edr.triggered", trigger_t_unix_s=t_trig, peak_g=round(peak_g, 2))
        self.run_in_storage(self._freeze, cap, peak_g, blocks, at_trigger or {})
        if self.request_rate is not None:
            self.request_rate(FULL_RATE_HZ)
        if float(t_s[-1]) >= cap.end_t_s:
            self._end_capture()

    def _end_capture(self) -> None:
        cap, self.capture = self.capture, None
        assert cap is not None, "ended a capture that was not running"
        self.run_in_storage(self._finish, cap)
        if self.request_rate is not None:
            self.request_rate(None)

    # -- on the storage thread --

    def _failed(self, cap: Capture, what: str, exc: sqlite3.Error) -> None:
        """A write the card refused: counted, logged on the window's first failure. The job
        ends here: an exception left in the storage thread's future would be seen by no
        one. The blocks already committed stay readable."""
        st = self.store.stats
        st.write_failures += 1
        st.last_failure = f"{what}: {exc}"
        if not cap.failed:
            cap.failed = True
            log.error(
                "edr.write_failed",
                what=what,
                error=str(exc),
                edr_id=cap.edr_id,
                trigger_t_unix_s=cap.trigger_t_s,
                failures=st.write_failures,
            )

    def _freeze(
        self,
        cap: Capture,
        peak_g: float,
        blocks: list[tuple[np.ndarray, np.ndarray]],
        at_trigger: dict[str, Any],
    ) -> None:
        try:
            cap.edr_id = self.store.begin_window(
                cap.trigger_t_s,
                peak_g,
                blocks,
                gyro_range_dps=self.gyro_range_dps,
                mounting=self.mounting,
                at_trigger=at_trigger,
            )
        except sqlite3.Error as exc:
            self._failed(cap, "pre-trigger window", exc)
            return
        if cap.edr_id is not None and self.on_pre_committed is not None:
            self.on_pre_committed(cap.edr_id)

    def _append(self, cap: Capture, words: np.ndarray, t_s: np.ndarray) -> None:
        if cap.edr_id is not None:
            try:
                self.store.append_post(cap.edr_id, words, t_s)
            except sqlite3.Error as exc:
                self._failed(cap, "post-trigger block", exc)

    def _finish(self, cap: Capture) -> None:
        if cap.edr_id is not None:
            try:
                self.store.finish_window(cap.edr_id)
            except sqlite3.Error as exc:
                self._failed(cap, "summary", exc)

    def attach_event(self, event: dict[str, Any]) -> Capture | None:
        """Give a crash's driving event (an impact) to the window it falls in (a storage
        job); that window's capture, or None."""
        for cap in reversed(self.captures):
            if cap.trigger_t_s - 1.0 <= event["start_s"] <= cap.end_t_s:
                self.run_in_storage(self._set_event, cap, event)
                return cap
        return None

    def _set_event(self, cap: Capture, event: dict[str, Any]) -> None:
        if cap.edr_id is not None:
            try:
                self.store.set_event(cap.edr_id, event)
            except sqlite3.Error as exc:
                self._failed(cap, "driving event", exc)
