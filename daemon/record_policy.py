"""Which heading records to keep: save on turn, distance, period, and on every change of state.

The daemon cuts a candidate record each `heading_interval_s` of sensor time (1 Hz). Sending
all of them costs ~1.4 MB per driven hour; a tracker keeps far fewer and still draws the same
track. `RecordPolicy.offer(candidate)` says whether to save a candidate, and why:

- always: the first candidate; motion starting or stopping; the GPS fix lost or regained;
  the magnetometer judged bad or good again; a candidate carrying event markers;
- while moving: the heading has turned by >= `min_angle_deg` since the last saved record,
  the car is >= `min_distance_m` from it, or `max_period_s` has passed since it;
- while stopped: `stop_period_s` has passed since the last saved record;
- `min_period_s` bounds the rate: a save that falls sooner is held (not lost) and made at the
  first candidate allowed, except events and live tracking, which are never held;
- live tracking (`go_live(until_s)`): every candidate until that sensor time.

The opening window (`max_deviation_deg` > 0) replaces the angle rule: the policy keeps the
candidates offered since the last saved record (while moving, at most WINDOW_CANDIDATES) and,
when the heading interpolated in time from that record to the current candidate would miss
one of them by more than `max_deviation_deg` (or, with `max_offset_m`, a position lies
farther than that from the straight line between the two), says `save_previous`: the
candidate before, the last one the line still fitted, is saved. A steady turn then costs its
start and its end; a straight, nothing but `max_period_s` and `min_distance_m`.

A turn is also marked where it started: when the angle rule fires and the candidate just
before was not saved, the decision says `save_previous` (the caller keeps that one candidate;
the policy keeps only numbers). Without it, a record 30 s before a corner and one inside it
are joined by a straight line that puts the turn's start 30 s too early.

Motion comes from the GPS speed with hysteresis: moving from `moving_speed_mps` up, stopped
below `moving_speed_mps - moving_hysteresis_mps`; no speed (no fix) keeps the current state.

Pure: no I/O and no clock of its own; time is the candidates' own sensor time (Unix s). Its
state is one small dataclass (`PolicyState`, to_dict/from_dict) for the daemon to persist.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from gyrogate.floats import finite_or_none
from gyrogate.settings import setting

if TYPE_CHECKING:
    from gyrogate.records import HeadingRecord

EARTH_RADIUS_M = 6_371_008.8

# Why a record was saved (Decision.reason), in the order the rules are tried.
REASONS = (
    "first",
    "live",
    "event",
    "motion_start",
    "motion_stop",
    "gps_lost",
    "gps_regained",
    "mag_bad",
    "mag_good",
    "angle",
    "deviation",
    "window_full",
    "distance",
    "period",
    "stop_period",
)

POLICIES = ("tracker", "every_second")


@dataclass(frozen=True)
class RecordPolicySettings:
    """[records]: which 1 Hz candidate records are saved and sent (defaults tuned with
    `gyrogate bench onair` on the tuning seeds; docs/wire.md has the trade-off table)."""

    min_angle_deg: float = setting(
        6.0,
        unit="deg",
        doc="save when the heading has turned by this much since the last saved record "
        "(while moving)",
        min=0.5,
        max=180.0,
    )
    min_distance_m: float = setting(
        300.0,
        unit="m",
        doc="save when the car is this far from the last saved record (while moving)",
        min=1.0,
    )
    max_period_s: float = setting(
        30.0, unit="s", doc="longest time between saved records while moving", min=1.0
    )
    stop_period_s: float = setting(
        300.0, unit="s", doc="longest time between saved records while stopped", min=1.0
    )
    min_period_s: float = setting(
        1.0,
        unit="s",
        doc="shortest time between saved records (events and live tracking excepted)",
        min=0.0,
        max=3600.0,
    )
    moving_speed_mps: float = setting(
        2.0, unit="m/s", doc="GPS speed from which the car counts as moving", min=0.1, max=50.0
    )
    moving_hysteresis_mps: float = setting(
        0.7,
        unit="m/s",
        doc="the car counts as stopped again below moving_speed_mps minus this",
        min=0.0,
        max=50.0,
    )
    max_deviation_deg: float = setting(
        0.0,
        unit="deg",
        doc="the opening window (0: off, the angle rule instead): save the candidate before "
        "the current one when the heading interpolated in time from the last saved record "
        "to the current candidate would be off by more than this at any candidate in "
        "between (while moving); replaces min_angle_deg and mark_turn_start",
        min=0.0,
        max=180.0,
    )
    max_offset_m: float = setting(
        0.0,
        unit="m",
        doc="with the opening window (0: no position check): also save the candidate before "
        "when a position in between is farther than this from the straight line from the "
        "last saved record to the current candidate",
        min=0.0,
    )
    mark_turn_start: bool = setting(
        True, doc="with the angle rule, also save the candidate before, where the turn began"
    )
    policy: str = setting(
        "tracker",
        doc="tracker: save by the rules above; every_second: save every candidate (one per "
        "daemon.heading_interval_s, 1 s by default), as before the policy existed",
        choices=POLICIES,
    )

    def __post_init__(self) -> None:
        if self.moving_hysteresis_mps >= self.moving_speed_mps:
            raise ValueError(
                f"moving_hysteresis_mps={self.moving_hysteresis_mps} must be below "
                f"moving_speed_mps={self.moving_speed_mps}"
            )
        if self.min_period_s > min(self.max_period_s, self.stop_period_s):
            raise ValueError("min_period_s must not exceed max_period_s nor stop_period_s")


@dataclass(frozen=True, slots=True)
class Candidate:
    """One candidate record: sensor time (Unix s), heading (deg true, NaN: none), position
    (deg, NaN: no fix), GPS speed (m/s, NaN: no fix), the record's flags, and event markers
    (names of what happened at this instant, e.g. "harsh_brake"; empty: none)."""

    t_s: float
    heading_deg: float
    lat_deg: float
    lon_deg: float
    speed_mps: float
    gps_ok: bool
    mag_ok: bool
    events: tuple[str, ...] = ()

    @classmethod
    def from_record(cls, record: HeadingRecord, events: tuple[str, ...] = ()) -> Candidate:
        """From a gyrogate.records.HeadingRecord."""
        return cls(
            record.t_unix_s,
            record.heading_deg,
            record.lat_deg,
            record.lon_deg,
            record.speed_mps,
            record.gps_ok,
            record.mag_ok,
            tuple(events),
        )


@dataclass(frozen=True, slots=True)
class Decision:
    """save: keep this candidate; save_previous: keep the candidate offered just before it
    too (it was not kept then); reason: why this candidate is kept, one of REASONS (empty when
    it is not); previous_reason: why the one before is ("turn_start", or a REASONS entry of
    the opening window)."""

    save: bool
    reason: str = ""
    save_previous: bool = False
    previous_reason: str = ""


SKIP = Decision(False)


@dataclass(slots=True)
class PolicyState:
    """Everything the policy remembers, all numbers (NaN: none yet)."""

    saved_t_s: float = math.nan
    saved_heading_deg: float = math.nan
    saved_lat_deg: float = math.nan
    saved_lon_deg: float = math.nan
    moving: bool = False
    gps_ok: bool | None = None  # the flags of the last candidate (None: none seen)
    mag_ok: bool | None = None
    previous_saved: bool = True  # the last candidate offered was saved (or there was none)
    held_reason: str = ""  # a save held back by min_period_s
    live_until_s: float = -math.inf
    # The opening window: the candidates offered since the last saved record, while moving,
    # each (t_s, heading_deg, lat_deg, lon_deg), at most WINDOW_CANDIDATES.
    window: list[tuple[float, float, float, float]] = dataclasses.field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            k: (finite_or_none(v) if isinstance(v, float) else v)
            for k, v in dataclasses.asdict(self).items()
            if k != "window"
        }
        out["window"] = [[finite_or_none(x) for x in w] for w in self.window]
        return out

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> PolicyState:
        """Restore to_dict's output; unknown keys are ignored, missing ones take defaults."""
        defaults = cls()
        kwargs: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name not in obj:
                continue
            value = obj[f.name]
            default = getattr(defaults, f.name)
            if f.name == "window":
                kwargs[f.name] = _window_from_json(value)
                continue
            if isinstance(default, float):
                if value is None:
                    value = default
                elif isinstance(value, bool) or not isinstance(value, int | float):
                    raise ValueError(f"{f.name} must be a number or null, got {value!r}")
                value = float(value)
            elif f.name == "held_reason":
                if value not in ("", *REASONS):
                    raise ValueError(f"held_reason {value!r} is not a reason")
            elif value is not None and not isinstance(value, bool):
                raise ValueError(f"{f.name} must be true or false, got {value!r}")
            elif value is None and f.name in ("moving", "previous_saved"):
                raise ValueError(f"{f.name} must be true or false, got null")
            kwargs[f.name] = value
        return cls(**kwargs)


WINDOW_CANDIDATES = 256  # the opening window's bound: then its last candidate is saved


def _window_from_json(value: Any) -> list[tuple[float, float, float, float]]:
    if not isinstance(value, list) or len(value) > WINDOW_CANDIDATES:
        raise ValueError(f"window must be a list of at most {WINDOW_CANDIDATES} entries")
    out = []
    for w in value:
        if not isinstance(w, list) or len(w) != 4:
            raise ValueError(f"window entry {w!r} is not [t_s, heading_deg, lat_deg, lon_deg]")
        xs = []
        for x in w:
            if x is None:
                xs.append(math.nan)
            elif isinstance(x, bool) or not isinstance(x, int | float):
                raise ValueError(f"window entry {w!r} must hold numbers or null")
            else:
                xs.append(float(x))
        if not math.isfinite(xs[0]):
            raise ValueError(f"window entry {w!r} has no time")
        out.append((xs[0], xs[1], xs[2], xs[3]))
    return out


def distance_m(lat1_deg: float, lon1_deg: float, lat2_deg: float, lon2_deg: float) -> float:
    """Great-circle distance (haversine, spherical Earth), metres."""
    p1, p2 = math.radians(lat1_deg), math.radians(lat2_deg)
    dp, dl = p2 - p1, math.radians(lon2_deg - lon1_deg)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2.0 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(a)))


def angle_between_deg(a_deg: float, b_deg: float) -> float:
    """Smallest turn from a to b, 0..180 degrees."""
    d = (b_deg - a_deg) % 360.0
    return min(d, 360.0 - d)


def signed_turn_deg(a_deg: float, b_deg: float) -> float:
    """The shorter turn from a to b, -180..180 degrees (positive: clockwise)."""
    return (b_deg - a_deg + 180.0) % 360.0 - 180.0


def _segment_distance_m(p: tuple[float, float], b: tuple[float, float]) -> float:
    """Distance from p to the segment from the origin to b, metres."""
    len2 = b[0] * b[0] + b[1] * b[1]
    u = 0.0 if len2 <= 0.0 else min(1.0, max(0.0, (p[0] * b[0] + p[1] * b[1]) / len2))
    return math.hypot(p[0] - u * b[0], p[1] - u * b[1])


class RecordPolicy:
    def __init__(
        self, settings: RecordPolicySettings | None = None, state: PolicyState | None = None
    ) -> None:
        self.settings = settings or RecordPolicySettings()
        self.state = state or PolicyState()

    def go_live(self, until_s: float) -> None:
        """Save every candidate until this sensor time (Unix s); a past time ends it."""
        self.state.live_until_s = float(until_s)

    def _motion(self, speed_mps: float) -> bool:
        s, moving = self.settings, self.state.moving
        if not math.isfinite(speed_mps):
            return moving
        if moving:
            return speed_mps >= s.moving_speed_mps - s.moving_hysteresis_mps
        return speed_mps >= s.moving_speed_mps

    def _forced_reason(self, c: Candidate, moving: bool) -> str:
        st = self.state
        if moving != st.moving:
            return "motion_start" if moving else "motion_stop"
        if st.gps_ok is not None and c.gps_ok != st.gps_ok:
            return "gps_regained" if c.gps_ok else "gps_lost"
        if st.mag_ok is not None and c.mag_ok != st.mag_ok:
            return "mag_good" if c.mag_ok else "mag_bad"
        return st.held_reason

    def _rule_reason(self, c: Candidate, moving: bool) -> str:
        s, st = self.settings, self.state
        since = c.t_s - st.saved_t_s
        if not moving:
            return "stop_period" if since >= s.stop_period_s else ""
        if (
            s.max_deviation_deg <= 0.0  # the opening window replaces the angle rule
            and math.isfinite(c.heading_deg)
            and math.isfinite(st.saved_heading_deg)
            and angle_between_deg(st.saved_heading_deg, c.heading_deg) >= s.min_angle_deg
        ):
            return "angle"
        if (
            c.gps_ok
            and math.isfinite(c.lat_deg)
            and math.isfinite(st.saved_lat_deg)
            and distance_m(st.saved_lat_deg, st.saved_lon_deg, c.lat_deg, c.lon_deg)
            >= s.min_distance_m
        ):
            return "distance"
        return "period" if since >= s.max_period_s else ""

    def _window_reason(self, c: Candidate) -> str:
        """The opening window: why the candidate before `c` is to be saved ("deviation":
        the line from the last saved record to `c` misses a candidate in between by more
        than max_deviation_deg or max_offset_m; "window_full": at WINDOW_CANDIDATES), or ""."""
        s, st = self.settings, self.state
        if not st.window:
            return ""
        if len(st.window) >= WINDOW_CANDIDATES:
            return "window_full"
        t0, span = st.saved_t_s, c.t_s - st.saved_t_s
        if span <= 0.0:
            return ""
        h0 = st.saved_heading_deg
        if math.isfinite(h0) and math.isfinite(c.heading_deg):
            # The fleet interpolates in time, the shorter way round (bench.onair).
            turn = signed_turn_deg(h0, c.heading_deg)
            for t, h, _, _ in st.window:
                if math.isfinite(h):
                    expected = h0 + turn * (t - t0) / span
                    if abs(signed_turn_deg(expected, h)) > s.max_deviation_deg:
                        return "deviation"
        lat0, lon0 = st.saved_lat_deg, st.saved_lon_deg
        if s.max_offset_m > 0.0 and c.gps_ok and math.isfinite(lat0) and math.isfinite(c.lat_deg):
            # East and north of the last saved position, metres (equirectangular: a window
            # spans a few hundred metres).
            ky = math.radians(1.0) * EARTH_RADIUS_M
            kx = ky * math.cos(math.radians(lat0))
            b = ((c.lon_deg - lon0) * kx, (c.lat_deg - lat0) * ky)
            for _, _, lat, lon in st.window:
                if math.isfinite(lat) and math.isfinite(lon):
                    p = ((lon - lon0) * kx, (lat - lat0) * ky)
                    if _segment_distance_m(p, b) > s.max_offset_m:
                        return "deviation"
        return ""

    def offer(self, c: Candidate) -> Decision:
        """Decide on the next candidate (candidates come in time order)."""
        s, st = self.settings, self.state
        moving = self._motion(c.speed_mps)
        window = ""
        if s.max_deviation_deg > 0.0:
            window = self._window_reason(c)
            previous = st.window[-1] if st.window else None
            if window and previous and previous[0] - st.saved_t_s < s.min_period_s:
                window = ""  # tried again at the next candidate
        if not math.isfinite(st.saved_t_s):
            decision = Decision(True, "first")
        elif c.t_s < st.live_until_s:
            decision = Decision(True, "live")
        elif c.events:
            decision = Decision(True, "event")
        else:
            reason = self._forced_reason(c, moving) or self._rule_reason(c, moving)
            if reason and c.t_s - st.saved_t_s < s.min_period_s:
                # Held: a change of state is not lost, only delayed to the first candidate
                # allowed; a rule (angle, distance, period) is simply tried again then.
                if reason not in ("angle", "distance", "period", "stop_period"):
                    st.held_reason = reason
                reason = ""
            decision = Decision(bool(reason), reason) if reason else SKIP
            if reason == "angle" and s.mark_turn_start and not st.previous_saved:
                decision = Decision(True, reason, save_previous=True, previous_reason="turn_start")
        if window and not decision.save_previous:
            # The window saves the candidate before, the last one the line still fitted.
            decision = Decision(
                decision.save, decision.reason, save_previous=True, previous_reason=window
            )
        if decision.save_previous and st.window:
            t, h, lat, lon = st.window[-1]
            self._saved(t, h, lat, lon, True)
        st.moving = moving
        st.gps_ok, st.mag_ok = c.gps_ok, c.mag_ok
        st.previous_saved = decision.save
        if decision.save:
            st.held_reason = ""
            self._saved(c.t_s, c.heading_deg, c.lat_deg, c.lon_deg, c.gps_ok)
        elif s.max_deviation_deg > 0.0 and moving:
            fix = c.gps_ok and math.isfinite(c.lat_deg) and math.isfinite(c.lon_deg)
            lat, lon = (c.lat_deg, c.lon_deg) if fix else (math.nan, math.nan)
            st.window.append((c.t_s, c.heading_deg, lat, lon))
        else:
            st.window.clear()
        return decision

    def _saved(
        self, t_s: float, heading_deg: float, lat_deg: float, lon_deg: float, gps_ok: bool
    ) -> None:
        st = self.state
        st.saved_t_s = t_s
        st.window.clear()
        if math.isfinite(heading_deg):
            st.saved_heading_deg = heading_deg
        if gps_ok and math.isfinite(lat_deg) and math.isfinite(lon_deg):
            st.saved_lat_deg, st.saved_lon_deg = lat_deg, lon_deg


class RecordSelector:
    """The policy applied to the pipeline's candidate records, in order: `select(candidates)`
    returns the ones to save (a turn's `save_previous` brings back the candidate held from
    the call before, so it may span blocks). With `policy = "every_second"` every candidate is
    saved. Counts what it saw and why it saved, for the daemon's status."""

    def __init__(self, settings: RecordPolicySettings | None = None) -> None:
        self.settings = settings or RecordPolicySettings()
        self.policy = RecordPolicy(self.settings)
        self.every = self.settings.policy == "every_second"
        self._previous: HeadingRecord | None = None  # the last candidate, when not saved
        self.candidates = 0
        self.saved = 0
        self.reasons: dict[str, int] = {}

    def go_live(self, until_s: float) -> None:
        self.policy.go_live(until_s)

    def select(self, candidates: list[HeadingRecord]) -> list[HeadingRecord]:
        out = []
        for rec in candidates:
            self.candidates += 1
            if self.every:
                out.append(rec)
                continue
            d = self.policy.offer(Candidate.from_record(rec))
            if d.save_previous and self._previous is not None:
                out.append(self._previous)
                self._count(d.previous_reason or "turn_start")
            if d.save:
                out.append(rec)
                self._count(d.reason)
            self._previous = None if d.save else rec
        self.saved += len(out) if self.every else 0
        return out

    def _count(self, reason: str) -> None:
        self.saved += 1
        self.reasons[reason] = self.reasons.get(reason, 0) + 1

    def status(self) -> dict[str, Any]:
        live = self.policy.state.live_until_s
        return {
            "policy": self.settings.policy,
            "candidates": self.candidates,
            "saved": self.saved,
            "reasons": dict(sorted(self.reasons.items())),
            "live_until_unix_s": live if math.isfinite(live) else None,
        }
