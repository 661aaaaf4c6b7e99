"""Driving events from the accelerometer: harsh braking, acceleration, cornering, impacts.

Streaming and pure: `EventDetector.feed` takes a block of samples in the vehicle frame (FRD:
x forward, y right, z down; specific force in g, at rest level a = (0, 0, -1)) with their
times, and optionally the GPS fixes that fell in the block and a heading per sample; it returns
the events that are complete. Everything it remembers between blocks is one `EventState`
(`to_dict` / `from_dict`), so a restart resumes where it stopped.

Gravity is a low-pass of the specific force (`gravity_tau_s`) that stands still while the car
is manoeuvring, so a slope or a parked tilt is taken out and a long stop is not learned away.
What is left is the car's own acceleration: its x is the longitudinal (braking negative), its
y the lateral. Harsh events are the smoothed (`smooth_tau_s`) horizontal acceleration beyond a
threshold for a minimum time; an impact is the raw horizontal acceleration beyond
`impact_g` for `impact_min_s` (tens of ms, too short for a driver to cause).

With GPS, a braking must show a speed drop and an acceleration a speed gain between the fix
before and the fix after it (a knock on the dashboard or a pothole shows neither); events
without fixes around them are kept and say so (`gps_checked` False).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gyrogate.floats import finite_or_none
from gyrogate.settings import setting

G0_MPS2 = 9.80665
KINDS = ("braking", "acceleration", "cornering", "impact")


@dataclass(frozen=True)
class EventSettings:
    """Thresholds of the driving events ([events] section)."""

    braking_g: float = setting(
        0.35, unit="g", doc="harsh braking: deceleration beyond this", min=0.05, max=2.0
    )
    acceleration_g: float = setting(
        0.35, unit="g", doc="harsh acceleration: acceleration beyond this", min=0.05, max=2.0
    )
    cornering_g: float = setting(
        0.4, unit="g", doc="harsh cornering: lateral acceleration beyond this", min=0.05, max=2.0
    )
    min_duration_s: float = setting(
        0.3,
        unit="s",
        doc="a harsh braking, acceleration or cornering lasts at least this long",
        min=0.0,
        max=5.0,
    )
    merge_gap_s: float = setting(
        0.5,
        unit="s",
        doc="two spells of one kind closer than this are one event (a brake pumped)",
        min=0.0,
        max=5.0,
    )
    smooth_tau_s: float = setting(
        0.1,
        unit="s",
        doc="time constant of the low-pass on the harsh-event signal (road and engine "
        "vibration out, a driver's input in)",
        min=0.0,
        max=2.0,
    )
    grip_g: float = setting(
        1.5,
        unit="g",
        doc="the harsh-event signal is clipped here: tyres give no more, the rest is an impact",
        min=0.5,
        max=5.0,
    )
    impact_g: float = setting(
        2.5, unit="g", doc="impact: horizontal acceleration beyond this", min=0.5, max=18.0
    )
    impact_min_s: float = setting(
        0.01, unit="s", doc="impact: lasting at least this long (raw samples)", min=0.0, max=1.0
    )
    impact_edge_g: float = setting(
        1.0,
        unit="g",
        doc="an impact's start, end and delta-v span where the horizontal acceleration is "
        "above this (about the most tyres give, so a braking is not counted in)",
        min=0.1,
        max=18.0,
    )
    saturation_g: float = setting(
        18.0,
        unit="g",
        doc="an axis at or beyond this is flagged saturated (the ADIS16405's range)",
        min=1.0,
    )
    gravity_tau_s: float = setting(
        10.0, unit="s", doc="time constant of the gravity estimate", min=0.5, max=600.0
    )
    quiet_g: float = setting(
        0.12,
        unit="g",
        doc="the gravity estimate learns only while the horizontal acceleration is below this",
        min=0.01,
        max=1.0,
    )
    max_gap_s: float = setting(
        1.0,
        unit="s",
        doc="samples further apart than this (a lost link) end the spell in progress",
        min=0.01,
    )
    gps_wait_s: float = setting(
        3.0,
        unit="s",
        doc="an event waits this long (sensor time) for the fix after it before it is given "
        "without one",
        min=0.0,
        max=30.0,
    )
    gps_check_fraction: float = setting(
        0.3,
        doc="with GPS, braking (acceleration) needs a speed drop (gain) of at least this "
        "fraction of the event's delta-v",
        min=0.0,
        max=1.0,
    )


@dataclass
class DrivingEvent:
    """One event. Times in the input's seconds; delta-v signed along the event's axis
    (braking negative, cornering right positive), an impact's is the size of the change."""

    kind: str
    start_s: float
    end_s: float
    peak_g: float
    delta_v_mps: float
    speed_before_mps: float | None = None
    speed_after_mps: float | None = None
    heading_deg: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    saturated: bool = False
    gps_checked: bool = False

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DrivingEvent:
        return cls(**d)


def _new_run() -> dict[str, Any]:
    # one spell above threshold (`open`), and the event it belongs to (`start_s` ...)
    return {"open": False, "start_s": None, "end_s": None, "peak_g": 0.0, "dv_mps": 0.0,
            "dvy_mps": 0.0, "heading_deg": None, "saturated": False, "fix": None,
            "strong_s": 0.0}  # fmt: skip


@dataclass
class EventState:
    """Everything the detector carries from one block to the next (plain values)."""

    gravity_g: list[float] | None = None
    smooth_g: list[float] = field(default_factory=lambda: [0.0, 0.0])
    t_last_s: float | None = None
    runs: dict[str, dict[str, Any]] = field(default_factory=lambda: {k: _new_run() for k in KINDS})
    # the last fix: t, speed, lat, lon
    fix: list[float] | None = None
    waiting: list[dict[str, Any]] = field(default_factory=list)
    rejected: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EventState:
        d = dict(d)
        d["runs"] = {k: {**_new_run(), **d.get("runs", {}).get(k, {})} for k in KINDS}
        return cls(**d)


def median_of(x: np.ndarray) -> float:
    """np.median of a 1-D float array, to the bit (the middle value, or the mean of the two
    middle ones; NaN if any is NaN), without np.median's general machinery, which costs
    tens of microseconds on a block's 40 values."""
    n = len(x)
    if n == 0 or np.isnan(x).any():
        return float(np.median(x))  # NaN, with np.median's warning for an empty array
    k = n // 2
    part = np.partition(x, (k - 1, k) if n % 2 == 0 else k)
    return float(part[k]) if n % 2 else (float(part[k - 1]) + float(part[k])) / 2.0


def _ema(x: np.ndarray, y0: np.ndarray, alpha: float) -> np.ndarray:
    """First-order low-pass y[n] = alpha y[n-1] + (1 - alpha) x[n], vectorized in chunks short
    enough that alpha**-n stays well inside float64."""
    if alpha <= 0.0:
        return x.copy()
    out = np.empty_like(x)
    chunk = max(1, int(math.log(1e4) / -math.log(alpha))) if alpha < 1.0 else len(x)
    y = np.asarray(y0, dtype=float)
    for lo in range(0, len(x), chunk):
        xs = x[lo : lo + chunk]
        n = np.arange(1, len(xs) + 1, dtype=float)
        p = alpha**n
        shape = (-1,) + (1,) * (xs.ndim - 1)
        acc = np.cumsum(xs * ((1.0 - alpha) / p).reshape(shape), axis=0)
        out[lo : lo + len(xs)] = p.reshape(shape) * (y + acc)
        y = out[lo + len(xs) - 1]
    return out


class EventDetector:
    def __init__(self, settings: EventSettings | None = None, state: EventState | None = None):
        self.settings = settings or EventSettings()
        self.state = state or EventState()

    def feed(
        self,
        t_s: np.ndarray,
        accel_g: np.ndarray,
        gps_t_s: np.ndarray | None = None,
        gps_speed_mps: np.ndarray | None = None,
        gps_lat_deg: np.ndarray | None = None,
        gps_lon_deg: np.ndarray | None = None,
        heading_deg: np.ndarray | None = None,
    ) -> list[DrivingEvent]:
        """One block: sample times (s, increasing), specific force (N, 3) in g in the vehicle
        frame; the block's valid GPS fixes (times, speed; position optional) and a heading
        per sample (deg) if known. Returns the events complete so far, in order of end."""
        st, cfg = self.state, self.settings
        t = np.asarray(t_s, dtype=float)
        a = np.asarray(accel_g, dtype=float).reshape(-1, 3)
        fixes = self._fixes(gps_t_s, gps_speed_mps, gps_lat_deg, gps_lon_deg)
        if len(t) == 0:
            return self._release(fixes, st.t_last_s)
        if len(t) > 1:
            dt = max(1e-4, median_of(np.diff(t)))
        elif st.t_last_s is not None:
            dt = min(0.1, max(1e-4, float(t[0]) - st.t_last_s))
        else:
            dt = 1.0 / 240.0
        if st.t_last_s is not None and float(t[0]) - st.t_last_s > cfg.max_gap_s:
            # nothing is known of the gap: a spell does not run across it
            for run in st.runs.values():
                run["open"] = False
        dyn, raw_dyn, ok = self._dynamic(a, dt)
        heading = None if heading_deg is None else np.asarray(heading_deg, dtype=float)
        # NaN compares false and inf true, as nan_to_num's 0 and largest float would
        sat = (np.abs(a) >= cfg.saturation_g).any(axis=1)

        horiz = np.hypot(raw_dyn[:, 0], raw_dyn[:, 1])
        signals = {
            "braking": (-dyn[:, 0], cfg.braking_g, cfg.min_duration_s, dyn[:, 0]),
            "acceleration": (dyn[:, 0], cfg.acceleration_g, cfg.min_duration_s, dyn[:, 0]),
            "cornering": (np.abs(dyn[:, 1]), cfg.cornering_g, cfg.min_duration_s, dyn[:, 1]),
            "impact": (horiz, cfg.impact_g, cfg.impact_min_s, raw_dyn[:, 0]),
        }
        done: list[dict[str, Any]] = []
        for kind, (value, threshold, min_s, signed) in signals.items():
            done += self._track(
                kind, t, dt, value, threshold, min_s, signed, raw_dyn, ok, heading, sat, fixes
            )
        for f in fixes:
            st.fix = f
        st.t_last_s = float(t[-1])
        st.waiting += done
        st.waiting.sort(key=lambda e: e["end_s"])
        return self._release(fixes, st.t_last_s)

    # --- pieces ---

    @staticmethod
    def _fixes(
        t: np.ndarray | None,
        v: np.ndarray | None,
        lat: np.ndarray | None,
        lon: np.ndarray | None,
    ) -> list[list[float]]:
        if t is None or v is None:
            return []
        t = np.asarray(t, dtype=float)
        v = np.asarray(v, dtype=float)
        lat = np.full(len(t), np.nan) if lat is None else np.asarray(lat, dtype=float)
        lon = np.full(len(t), np.nan) if lon is None else np.asarray(lon, dtype=float)
        keep = np.isfinite(t) & np.isfinite(v)
        rows = zip(t[keep], v[keep], lat[keep], lon[keep], strict=True)
        return [list(map(float, r)) for r in rows]

    def _dynamic(self, a: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The car's own acceleration (g): smoothed x, y for the harsh events, raw x, y, z;
        and which samples are finite."""
        st, cfg = self.state, self.settings
        fin = np.isfinite(a)  # one mask for the block (inf made NaN stays not finite)
        rows_ok = fin.all(axis=1)
        # A block with every sample finite (nearly all of them) needs no filling in.
        all_ok = bool(rows_ok.all())
        if not all_ok:
            a = np.where(fin, a, np.nan)
        filled = a if all_ok else np.where(fin, a, 0.0)
        if st.gravity_g is None:
            first = a[rows_ok]
            st.gravity_g = list(map(float, first[0])) if len(first) else [0.0, 0.0, -1.0]
        alpha_g = math.exp(-dt / cfg.gravity_tau_s)
        # learn gravity one second at a time, from the quiet samples only
        step = max(1, round(1.0 / dt))
        grav = np.empty_like(filled)
        for lo in range(0, len(a), step):
            g0 = np.array(st.gravity_g)
            seg = filled[lo : lo + step]
            h = np.hypot(seg[:, 0] - g0[0], seg[:, 1] - g0[1])
            quiet = (h < cfg.quiet_g) & rows_ok[lo : lo + step]
            x = np.where(quiet[:, None], seg, g0)
            grav[lo : lo + step] = _ema(x, g0, alpha_g)
            st.gravity_g = list(map(float, grav[lo + len(seg) - 1]))
        raw = a - grav if all_ok else np.where(fin, a - grav, 0.0)
        # np.clip's own arithmetic (the larger, then the smaller; NaN kept) without its
        # argument handling, a fair share of a block's cost
        clipped = np.minimum(np.maximum(raw[:, :2], -cfg.grip_g), cfg.grip_g)
        alpha_s = math.exp(-dt / cfg.smooth_tau_s) if cfg.smooth_tau_s > 0 else 0.0
        smooth = _ema(clipped, np.array(st.smooth_g), alpha_s)
        st.smooth_g = list(map(float, smooth[-1]))
        return smooth, raw, rows_ok

    def _track(
        self,
        kind: str,
        t: np.ndarray,
        dt: float,
        value: np.ndarray,
        threshold: float,
        min_s: float,
        signed: np.ndarray,
        raw: np.ndarray,
        ok: np.ndarray,
        heading: np.ndarray | None,
        sat: np.ndarray,
        fixes: list[list[float]],
    ) -> list[dict[str, Any]]:
        """Spells of `value` above `threshold` merged into events; those that are over."""
        cfg = self.settings
        run = self.state.runs[kind]
        gap = cfg.merge_gap_s if kind != "impact" else 0.0
        # an impact is tracked from its edges; it counts if it is strong for long enough
        edge = cfg.impact_edge_g if kind == "impact" else threshold
        above = (value > min(edge, threshold)) & ok
        out: list[dict[str, Any]] = []
        if not above.any():
            # Nearly every block of every kind: no spell, only the end of one to see to.
            run["open"] = False
            if run["start_s"] is not None and float(t[-1]) - run["end_s"] > gap:
                out += self._close(kind, run, min_s)
            return out
        edges = np.nonzero(above[1:] != above[:-1])[0] + 1  # where `above` changes
        bounds = np.concatenate([[0], edges, [len(t)]])
        for lo, hi in itertools.pairwise(bounds):
            if lo == hi:
                continue
            if not above[lo]:
                if run["open"]:
                    run["open"] = False
                continue
            t0 = float(t[lo])
            if not run["open"]:
                pending = run["start_s"] is not None
                if pending and t0 - run["end_s"] > gap + dt:
                    out += self._close(kind, run, min_s)
                    pending = False
                if not pending:
                    run.update(_new_run())
                    run["start_s"] = t0
                    h = math.nan if heading is None else float(heading[lo])
                    run["heading_deg"] = finite_or_none(h)
                    run["fix"] = self._fix_before(t0, fixes)
                run["open"] = True
            run["end_s"] = float(t[hi - 1]) + dt
            run["peak_g"] = max(run["peak_g"], float(value[lo:hi].max()))
            run["strong_s"] += float((value[lo:hi] > threshold).sum()) * dt
            if kind == "impact":
                run["dv_mps"] += float(raw[lo:hi, 0].sum()) * dt * G0_MPS2
                run["dvy_mps"] += float(raw[lo:hi, 1].sum()) * dt * G0_MPS2
            else:
                run["dv_mps"] += float(signed[lo:hi].sum()) * dt * G0_MPS2
            run["saturated"] = run["saturated"] or bool(sat[lo:hi].any())
        if not above[-1] and run["start_s"] is not None and float(t[-1]) - run["end_s"] > gap:
            out += self._close(kind, run, min_s)
        return out

    def _fix_before(self, t0: float, fixes: list[list[float]]) -> list[float] | None:
        before = [f for f in fixes if f[0] <= t0]
        return before[-1] if before else self.state.fix

    def _close(self, kind: str, run: dict[str, Any], min_s: float) -> list[dict[str, Any]]:
        ev = None
        long_s = run["strong_s"] if kind == "impact" else run["end_s"] - run["start_s"]
        if long_s >= min_s - 1e-9:
            dv = run["dv_mps"]
            if kind == "impact":
                dv = math.hypot(run["dv_mps"], run["dvy_mps"])
            fix = run.get("fix")
            ev = {
                "kind": kind,
                "start_s": run["start_s"],
                "end_s": run["end_s"],
                "peak_g": run["peak_g"],
                "delta_v_mps": dv,
                "speed_before_mps": None if fix is None else fix[1],
                "heading_deg": run["heading_deg"],
                "lat_deg": None if fix is None or math.isnan(fix[2]) else fix[2],
                "lon_deg": None if fix is None or math.isnan(fix[3]) else fix[3],
                "saturated": run["saturated"],
                "fix_before_s": None if fix is None else fix[0],
            }
        run.update(_new_run())
        return [ev] if ev else []

    def _release(self, fixes: list[list[float]], t_now: float | None) -> list[DrivingEvent]:
        """Events that have their fix after them, or waited long enough for it."""
        st, cfg = self.state, self.settings
        out: list[DrivingEvent] = []
        keep: list[dict[str, Any]] = []
        for e in st.waiting:
            after = next((f for f in fixes if f[0] >= e["end_s"]), None)
            if after is None and st.fix is not None and st.fix[0] >= e["end_s"]:
                after = st.fix
            if after is None and (t_now is None or t_now - e["end_s"] < cfg.gps_wait_s):
                keep.append(e)
                continue
            ev = {k: v for k, v in e.items() if k != "fix_before_s"}
            ev["speed_after_mps"] = None if after is None else after[1]
            checked = ev["speed_before_mps"] is not None and after is not None
            ev["gps_checked"] = checked
            if checked and ev["kind"] in ("braking", "acceleration"):
                change = ev["speed_after_mps"] - ev["speed_before_mps"]
                need = cfg.gps_check_fraction * abs(ev["delta_v_mps"])
                if (ev["kind"] == "braking" and -change < need) or (
                    ev["kind"] == "acceleration" and change < need
                ):
                    st.rejected += 1
                    continue
            out.append(DrivingEvent(**ev))
        st.waiting = keep
        return out

    def flush(self) -> list[DrivingEvent]:
        """At the end of a recording: close what is open and give everything still waiting."""
        st = self.state
        for kind in KINDS:
            run = st.runs[kind]
            if run["start_s"] is not None:
                min_s = (
                    self.settings.impact_min_s
                    if kind == "impact"
                    else (self.settings.min_duration_s)
                )
                st.waiting += self._close(kind, run, min_s)
        st.waiting.sort(key=lambda e: e["end_s"])
        return self._release([], math.inf)


def detect_series(
    t_s: np.ndarray,
    accel_g: np.ndarray,
    gps_t_s: np.ndarray | None = None,
    gps_speed_mps: np.ndarray | None = None,
    gps_lat_deg: np.ndarray | None = None,
    gps_lon_deg: np.ndarray | None = None,
    heading_deg: np.ndarray | None = None,
    settings: EventSettings | None = None,
    block_s: float = 1.0,
) -> tuple[list[DrivingEvent], EventState]:
    """A whole recording fed block by block as the gateway would (valid fixes only), then
    flushed: its events and the detector's final state."""
    det = EventDetector(settings)
    t = np.asarray(t_s, dtype=float)
    a = np.asarray(accel_g, dtype=float)
    gt = np.zeros(0) if gps_t_s is None else np.asarray(gps_t_s, dtype=float)
    cols = [gps_speed_mps, gps_lat_deg, gps_lon_deg]
    gcols = [None if c is None else np.asarray(c, dtype=float) for c in cols]
    out: list[DrivingEvent] = []
    if len(t) == 0:
        return out, det.state
    edges = np.arange(t[0], t[-1] + block_s, block_s)
    lo_i = np.searchsorted(t, edges[:-1], side="left")
    hi_i = np.searchsorted(t, edges[1:], side="left")
    hi_i[-1] = len(t)
    g_lo = np.searchsorted(gt, edges[:-1], side="left")
    g_hi = np.searchsorted(gt, edges[1:], side="left")
    g_hi[-1] = len(gt)
    for lo, hi, glo, ghi in zip(lo_i, hi_i, g_lo, g_hi, strict=True):
        if hi <= lo:
            continue
        speed, lat, lon = (None if c is None else c[glo:ghi] for c in gcols)
        out += det.feed(
            t[lo:hi],
            a[lo:hi],
            gt[glo:ghi],
            speed,
            lat,
            lon,
            heading_deg=None if heading_deg is None else np.asarray(heading_deg)[lo:hi],
        )
    out += det.flush()
    return out, det.state
