"""The car's true motion: a route of segments, a driver's speed profile, body attitude.

The drive is computed once, vectorized, on a fixed time grid (`GRID_HZ`); everything smooth
(attitude, rates, specific force, position) is then linearly interpolated from that grid. The
body rates are derived from the Euler angles and their rates (FRD, ZYX yaw-pitch-roll), so
integrating them reproduces the attitude; the specific force is R^T (a_ned - g_ned) in g.

Route: distance-domain curvature (clothoid-eased turns, roundabouts, lane changes), speed
limits, stop lines. Driver: follows the speed limits looking ahead (braking envelope), with
limited acceleration, braking and jerk, and waits at stop lines. Attitude: road grade and
camber/banking plus the suspension's response (pitch from longitudinal, roll from lateral
acceleration, a damped second-order system).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gyrogate.sim.scenario import Scenario, SegmentSettings

GRID_HZ = 100.0
G0_MPS2 = 9.80665
_DS_M = 0.5  # distance grid of the route
_CONTROL_HZ = 20.0  # the driver's decision rate
_WGS84_A_M = 6378137.0
_WGS84_E2 = 6.69437999014e-3


@dataclass
class Route:
    """Distance-domain description: curvature (1/m, positive right), speed limit (m/s)."""

    s_m: np.ndarray
    curvature_per_m: np.ndarray
    limit_mps: np.ndarray
    stops: list[tuple[float, float]]  # (distance m, wait s)
    turns_at_m: list[float]  # where a turn or roundabout starts
    lap_m: float | None = None  # length of one lap (explicit routes)

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])


def _smoothstep5(u: np.ndarray) -> np.ndarray:
    return u * u * u * (10 - 15 * u + 6 * u * u)


class _RouteBuilder:
    def __init__(self) -> None:
        self.kappa: list[np.ndarray] = []
        self.limit: list[np.ndarray] = []
        self.stops: list[tuple[float, float]] = []
        self.turns: list[float] = []
        self.s = 0.0

    def _add(self, kappa: np.ndarray, limit_mps: float) -> None:
        self.kappa.append(kappa)
        self.limit.append(np.full(len(kappa), limit_mps))
        self.s += len(kappa) * _DS_M

    def straight(self, length_m: float, limit_mps: float) -> None:
        self._add(np.zeros(max(1, round(length_m / _DS_M))), limit_mps)

    def arc(self, angle_rad: float, radius_m: float, limit_mps: float) -> None:
        """A turn eased in and out with clothoids: curvature ramps linearly to 1/R."""
        total = abs(angle_rad) * radius_m
        ramp = 0.4 * total
        n_ramp = max(1, round(ramp / _DS_M))
        n_hold = max(0, round((total - ramp) / _DS_M))
        k = math.copysign(1.0 / radius_m, angle_rad)
        up = (np.arange(n_ramp) + 0.5) / n_ramp * k
        kappa = np.concatenate([up, np.full(n_hold, k), up[::-1]])
        # exact heading change despite rounding to the grid
        kappa *= angle_rad / (kappa.sum() * _DS_M)
        self._add(kappa, limit_mps)

    def turn(self, angle_rad: float, radius_m: float, limit_mps: float) -> None:
        self.turns.append(self.s)
        self.arc(angle_rad, radius_m, limit_mps)

    def roundabout(self, radius_m: float, exit_no: int, limit_mps: float) -> None:
        self.turns.append(self.s)
        entry = math.radians(60.0)
        circulate = math.radians(90.0 * exit_no - 60.0)
        r_entry = max(radius_m, 12.0)
        self.arc(entry, r_entry, limit_mps)
        self.arc(-circulate, radius_m, limit_mps)
        self.arc(entry, r_entry, limit_mps)

    def lane_change(self, length_m: float, width_m: float, side: str, limit_mps: float) -> None:
        n = max(4, round(length_m / _DS_M))
        u = (np.arange(n) + 0.5) / n
        kappa = width_m / length_m**2 * (60 * u - 180 * u**2 + 120 * u**3)
        self._add(-kappa if side == "left" else kappa, limit_mps)

    def stop(self, wait_s: float) -> None:
        self.stops.append((self.s, wait_s))

    def segment(self, seg: SegmentSettings) -> None:
        v = seg.speed_kmh / 3.6
        if seg.kind == "straight":
            self.straight(seg.length_m, v)
        elif seg.kind == "turn":
            self.turn(math.radians(seg.angle_deg), seg.radius_m, v)
        elif seg.kind == "roundabout":
            self.roundabout(seg.radius_m, seg.exit, v)
        elif seg.kind == "lane_change":
            self.lane_change(seg.length_m, seg.width_m, seg.side, v)
        elif seg.kind == "stop":
            self.stop(seg.wait_s)

    def build(self, lat_accel_mps2: float, lap_m: float | None) -> Route:
        self.straight(50.0, 8.0)  # room to stop after the last piece
        kappa = np.concatenate(self.kappa)
        limit = np.concatenate(self.limit)
        with np.errstate(divide="ignore"):
            curve_limit = np.sqrt(lat_accel_mps2 / np.abs(kappa))
        s = np.arange(len(kappa)) * _DS_M
        return Route(
            s_m=s,
            curvature_per_m=kappa,
            limit_mps=np.minimum(limit, curve_limit),
            stops=self.stops,
            turns_at_m=self.turns,
            lap_m=lap_m,
        )


def _random_route(sc: Scenario, rng: np.random.Generator, b: _RouteBuilder) -> None:
    """City blocks until the drive would outlast the scenario."""
    r = sc.route.random
    budget_s = sc.duration_s * 1.3 + 60.0
    t_est = 0.0
    while t_est < budget_s:
        v = rng.uniform(*r.speed_kmh) / 3.6
        length = rng.uniform(*r.block_m)
        if rng.random() < r.p_lane_change and length > 150:
            b.straight(length / 3, v)
            b.lane_change(max(40.0, 2.5 * v), 3.5, "left" if rng.random() < 0.5 else "right", v)
            b.straight(length / 3, v)
        else:
            b.straight(length, v)
        t_est += length / v
        if rng.random() < r.p_light:
            wait = rng.uniform(*r.wait_s)
            b.stop(wait)
            t_est += wait + 10.0
        x = rng.random()
        if x < r.p_roundabout:
            b.roundabout(rng.uniform(12.0, 25.0), int(rng.integers(1, 5)), v)
            t_est += 15.0
        elif x < r.p_roundabout + r.p_turn:
            angle = math.radians(rng.choice([-1.0, 1.0]) * rng.uniform(70.0, 110.0))
            b.turn(angle, rng.uniform(*r.turn_radius_m), v)
            t_est += 8.0


def build_route(sc: Scenario, rng: np.random.Generator) -> Route:
    b = _RouteBuilder()
    lap_m = None
    if sc.route.segments:
        for _ in range(sc.route.laps):
            start = b.s
            for seg in sc.route.segments:
                b.segment(seg)
            lap_m = b.s - start
    else:
        _random_route(sc, rng, b)
    return b.build(sc.driver.lat_accel_mps2, lap_m)


def _braking_envelope(limit: np.ndarray, brake_mps2: float) -> np.ndarray:
    """Highest speed at each point from which the driver can still meet every later limit."""
    env = limit.copy()
    two_b_ds = 2.0 * brake_mps2 * _DS_M
    nxt = float(env[-1])
    for i in range(len(env) - 2, -1, -1):
        cap = math.sqrt(nxt * nxt + two_b_ds)
        if env[i] > cap:
            env[i] = cap
        nxt = float(env[i])
    return env


@dataclass
class TruthEvent:
    """A driving event put into a drive: the detector's kind (braking, acceleration,
    cornering, impact), what caused it, where the acceleration is (s), its peak (g)."""

    kind: str
    label: str
    start_s: float
    end_s: float
    peak_g: float


def _speed_profile(
    sc: Scenario, route: Route
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[str, float, float]]]:
    """The driver at the control rate: times, speed (m/s) and acceleration (m/s^2), and the
    hard stops' phases (braking / acceleration, start s, end s)."""
    d = sc.driver
    dt = 1.0 / _CONTROL_HZ
    env = _braking_envelope(route.limit_mps, 0.7 * d.brake_mps2)
    stops = [(0.0, sc.standstill_s), *route.stops, (route.length_m - 20.0, math.inf)]
    n = math.ceil(sc.duration_s * _CONTROL_HZ) + 2
    v_out = np.zeros(n)
    a_out = np.zeros(n)
    s = v = a = 0.0
    wait_until = None
    k_stop = 0
    b_stop = 0.6 * d.brake_mps2
    last = len(env) - 1
    hard = sorted((e for e in sc.events if e.kind == "hard_stop"), key=lambda e: e.t_s)
    k_hard = 0
    phases: list[tuple[str, float, float]] = []
    # an emergency overrides the planner: [event, phase, when the phase began]
    emergency: list | None = None
    for i in range(n):
        t = i * dt
        v_out[i] = v
        a_out[i] = a
        if emergency is None and k_hard < len(hard) and t >= hard[k_hard].t_s and v > 1.0:
            emergency = [hard[k_hard], "brake", t]
            k_hard += 1
        if emergency is not None:
            ev, phase, since = emergency
            brake_mps2, go_mps2 = ev.peak_g * G0_MPS2, ev.restart_g * G0_MPS2
            if phase == "brake":
                a = max(-brake_mps2, a - brake_mps2 / ev.ramp_s * dt)
                v_new = v + a * dt
                if v_new <= 0.0:
                    v_new, a = 0.0, 0.0
                    phases.append(("braking", since, t + dt))
                    emergency = [ev, "wait", t + dt]
            elif phase == "wait":
                v_new, a = 0.0, 0.0
                if t >= since + ev.wait_s:
                    emergency = [ev, "go", t]
            else:
                a = min(go_mps2, a + go_mps2 / ev.ramp_s * dt)
                v_new = v + a * dt
                cruise = float(env[min(last, int((s + v * 0.6) / _DS_M))])
                if t - since >= ev.duration_s or v_new >= cruise:
                    phases.append(("acceleration", since, t))
                    emergency = None
            s += 0.5 * (v + v_new) * dt
            v = v_new
            continue
        s_stop, wait = stops[k_stop] if k_stop < len(stops) else (math.inf, 0.0)
        if wait_until is not None:
            if t < wait_until:
                continue
            wait_until = None
            k_stop += 1
            s_stop, wait = stops[k_stop] if k_stop < len(stops) else (math.inf, 0.0)
        ahead = s + v * 0.6
        target = float(env[min(last, int(ahead / _DS_M))])
        gap = s_stop - s - 1.0
        target = min(target, math.sqrt(2.0 * b_stop * max(0.0, gap)))
        a_max = d.accel_mps2 * max(0.2, 1.0 - v / 40.0)
        a_des = min(a_max, max(-d.brake_mps2, 1.2 * (target - v)))
        step = d.jerk_mps3 * dt
        a += min(step, max(-step, a_des - a))
        v_new = v + a * dt
        if v_new <= 0.03 and target < 0.3:
            # rolling to a halt: the last few cm/s vanish with the brake held
            v_new, a = 0.0, 0.0
            if gap < 4.0:
                wait_until = t + dt + wait
        v_new = max(0.0, v_new)
        s += 0.5 * (v + v_new) * dt
        v = v_new
    t_c = np.arange(n) * dt
    return t_c, v_out, a_out, phases


def _swerve_accel_mps2(sc: Scenario, t: np.ndarray) -> np.ndarray:
    """Lateral acceleration of the swerves (m/s^2, right positive): one sine period each."""
    out = np.zeros_like(t)
    for e in sc.events:
        if e.kind != "swerve":
            continue
        u = (t - e.t_s) / e.duration_s
        inside = (u >= 0.0) & (u <= 1.0)
        sign = 1.0 if e.side == "right" else -1.0
        out += np.where(inside, sign * e.peak_g * G0_MPS2 * np.sin(2 * math.pi * u), 0.0)
    return out


def _truth_events(
    sc: Scenario,
    phases: list[tuple[str, float, float]],
    t: np.ndarray,
    a_long: np.ndarray,
    a_lat: np.ndarray,
) -> list[TruthEvent]:
    """What was put in, where its acceleration is above half its peak (swerves and pulses:
    the whole of them)."""
    out = []
    for kind, t0, t1 in phases:
        sign = -1.0 if kind == "braking" else 1.0
        m = (t >= t0) & (t <= t1)
        acc = sign * a_long[m] / G0_MPS2
        peak = float(acc.max())
        strong = t[m][acc >= 0.5 * peak]
        # the planner takes over from a pull away still accelerating: follow it down
        end = float(strong[-1])
        if kind == "acceleration":
            after = np.flatnonzero((t > t1) & (a_long / G0_MPS2 < 0.5 * peak))
            end = float(t[after[0]]) if len(after) else float(t[-1])
        label = "hard_stop" if kind == "braking" else "hard_stop pull away"
        out.append(TruthEvent(kind, label, float(strong[0]), end, peak))
    for e in sc.events:
        if e.kind == "swerve":
            m = (t >= e.t_s) & (t <= e.t_s + e.duration_s)
            peak = float(np.abs(a_lat[m]).max()) / G0_MPS2 if m.any() else 0.0
            out.append(TruthEvent("cornering", "swerve", e.t_s, e.t_s + e.duration_s, peak))
        elif e.kind in ("kerb", "collision"):
            out.append(TruthEvent("impact", e.kind, e.t_s, e.t_s + e.duration_s, e.peak_g))
    return sorted(out, key=lambda x: x.start_s)


def pulse_specific_force_g(sc: Scenario, t: np.ndarray) -> np.ndarray:
    """The kerb strikes' and collisions' specific force (N, 3) in g, car FRD: half a sine.
    A kerb pushes the wheel up and the car sideways away from it; a car hit at the front
    is pushed backwards (with a little sideways)."""
    out = np.zeros((len(t), 3))
    for e in sc.events:
        if e.kind not in ("kerb", "collision"):
            continue
        u = (t - e.t_s) / e.duration_s
        shape = np.where((u >= 0.0) & (u <= 1.0), np.sin(math.pi * np.clip(u, 0.0, 1.0)), 0.0)
        side = 1.0 if e.side == "right" else -1.0
        if e.kind == "kerb":
            # the kerb on the right pushes the car left
            direction = np.array([-0.2, -side, 0.0])
        else:
            direction = np.array([-1.0, 0.25 * side, 0.0])
        direction *= e.peak_g / np.hypot(direction[0], direction[1])
        direction[2] = -e.vertical_g
        out += shape[:, None] * direction
    return out


def _hermite(t: np.ndarray, tk: np.ndarray, y: np.ndarray, dy: np.ndarray) -> np.ndarray:
    h = tk[1] - tk[0]
    i = np.clip((t / h).astype(np.int64), 0, len(tk) - 2)
    u = (t - tk[i]) / h
    h00 = 2 * u**3 - 3 * u**2 + 1
    h10 = u**3 - 2 * u**2 + u
    h01 = -2 * u**3 + 3 * u**2
    h11 = u**3 - u**2
    return h00 * y[i] + h10 * h * dy[i] + h01 * y[i + 1] + h11 * h * dy[i + 1]


def _cumtrapz(y: np.ndarray, dt: float) -> np.ndarray:
    out = np.empty_like(y)
    out[0] = 0.0
    np.cumsum(0.5 * (y[1:] + y[:-1]) * dt, out=out[1:])
    return out


def _second_order(x: np.ndarray, freq_hz: float, zeta: float, dt: float) -> np.ndarray:
    """A damped spring (unit DC gain) as a causal FIR of its impulse response."""
    wn = 2 * math.pi * freq_hz
    wd = wn * math.sqrt(1 - zeta**2)
    tt = np.arange(int(6.0 / (zeta * wn) / dt) + 1) * dt
    h = np.exp(-zeta * wn * tt) * np.sin(wd * tt)
    h /= h.sum()
    padded = np.concatenate([np.full(len(h) - 1, x[0]), x])
    return np.convolve(padded, h, mode="valid")


def deg_per_meter(lat_deg: float) -> tuple[float, float]:
    """Degrees of latitude per metre north and of longitude per metre east (WGS84)."""
    lat0 = math.radians(lat_deg)
    w = math.sqrt(1 - _WGS84_E2 * math.sin(lat0) ** 2)
    r_meridian = _WGS84_A_M * (1 - _WGS84_E2) / w**3
    r_normal = _WGS84_A_M / w
    return math.degrees(1.0 / r_meridian), math.degrees(1.0 / (r_normal * math.cos(lat0)))


def euler_to_dcm(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Body (FRD) to NED rotation matrices (N, 3, 3) for ZYX yaw-pitch-roll in radians."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    r = np.empty((*np.shape(yaw), 3, 3))
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return r


def body_rates(
    pitch: np.ndarray,
    roll: np.ndarray,
    yaw_rate: np.ndarray,
    pitch_rate: np.ndarray,
    roll_rate: np.ndarray,
) -> np.ndarray:
    """Body angular rate (p, q, r) in FRD from ZYX Euler angles and their rates (N, 3)."""
    sp, cp = np.sin(pitch), np.cos(pitch)
    sr, cr = np.sin(roll), np.cos(roll)
    p = roll_rate - yaw_rate * sp
    q = pitch_rate * cr + yaw_rate * sr * cp
    r = -pitch_rate * sr + yaw_rate * cr * cp
    return np.column_stack([p, q, r])


def _grade(route: Route, sc: Scenario, rng: np.random.Generator, s: np.ndarray) -> np.ndarray:
    """Road grade (rise/run) along the route: a few seeded undulations, periodic per lap."""
    amp = sc.road.grade_pct / 100.0
    if amp == 0.0:
        return np.zeros_like(s)
    wl = sc.road.grade_wavelength_m
    weights = (0.6, 0.3, 0.1)
    g = np.zeros_like(s)
    for k, w in enumerate(weights):
        lam = wl / (k + 1) * rng.uniform(0.8, 1.25)
        if route.lap_m:
            lam = route.lap_m / max(1, round(route.lap_m / lam))
        g += w * np.sin(2 * math.pi * s / lam + rng.uniform(0, 2 * math.pi))
    return amp * g


@dataclass
class Trajectory:
    """The true motion on the grid. Angles in radians (heading unwrapped), SI units."""

    t_s: np.ndarray
    distance_m: np.ndarray
    speed_mps: np.ndarray
    heading_rad: np.ndarray
    pitch_rad: np.ndarray
    roll_rad: np.ndarray
    course_rad: np.ndarray
    north_m: np.ndarray
    east_m: np.ndarray
    alt_m: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    rate_body_rps: np.ndarray  # (N, 3) FRD
    specific_force_g: np.ndarray  # (N, 3) FRD
    dcm: np.ndarray  # (N, 3, 3) body to NED
    rpm: np.ndarray
    route: Route
    v_ned_mps: np.ndarray  # (N, 3)
    turns: int = 0
    events: list[TruthEvent] = field(default_factory=list)

    @property
    def rate_hz(self) -> float:
        return GRID_HZ

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


def generate_trajectory(sc: Scenario, rng: np.random.Generator) -> Trajectory:
    """The whole drive of a scenario on the `GRID_HZ` grid."""
    route = build_route(sc, rng)
    t_c, v_c, a_c, phases = _speed_profile(sc, route)
    dt = 1.0 / GRID_HZ
    n = round(sc.duration_s * GRID_HZ) + 1
    t = np.arange(n) * dt
    v = np.maximum(_hermite(t, t_c, v_c, a_c), 0.0)
    s = _cumtrapz(v, dt)
    a_long = np.gradient(v, dt)

    kappa = np.interp(s, route.s_m, route.curvature_per_m)
    limit = np.interp(s, route.s_m, route.limit_mps)
    # leaving a level parking spot: grade and camber fade in over the first 30 m
    fade = _smoothstep5(np.clip(s / 30.0, 0.0, 1.0))
    s_road = np.mod(s, route.lap_m) if route.lap_m else s
    grade = _grade(route, sc, rng, s_road) * fade
    bank_g = np.clip(kappa * limit**2 / G0_MPS2, -0.5, 0.5)
    road_roll = np.radians(sc.road.camber_deg + sc.road.bank_deg_per_g * bank_g) * fade

    yaw_rate = kappa * v + _swerve_accel_mps2(sc, t) / np.maximum(v, 1.0)
    heading = math.radians(sc.place.start_heading_deg) + _cumtrapz(yaw_rate, dt)
    veh = sc.vehicle
    slip = kappa * (veh.slip_rear_m - veh.slip_us_s2pm * v**2)
    course = heading + slip

    a_lat = yaw_rate * v
    pitch_target = np.arctan(grade) + np.radians(veh.pitch_deg_per_g) * a_long / G0_MPS2
    roll_target = road_roll - np.radians(veh.roll_deg_per_g) * a_lat / G0_MPS2
    pitch = _second_order(pitch_target, veh.suspension_hz, 0.6, dt)
    roll = _second_order(roll_target, veh.suspension_hz, 0.6, dt)
    rates = body_rates(pitch, roll, yaw_rate, np.gradient(pitch, dt), np.gradient(roll, dt))

    v_h = v * np.cos(np.arctan(grade))
    v_ned = np.column_stack(
        [v_h * np.cos(course), v_h * np.sin(course), -v * np.sin(np.arctan(grade))]
    )
    a_ned = np.gradient(v_ned, dt, axis=0)
    north = _cumtrapz(v_ned[:, 0], dt)
    east = _cumtrapz(v_ned[:, 1], dt)
    alt = sc.place.alt_m - _cumtrapz(v_ned[:, 2], dt)
    dlat, dlon = deg_per_meter(sc.place.lat_deg)
    lat = sc.place.lat_deg + north * dlat
    lon = sc.place.lon_deg + east * dlon

    dcm = euler_to_dcm(heading, pitch, roll)
    f_ned = a_ned - np.array([0.0, 0.0, G0_MPS2])
    f_body = np.einsum("nji,nj->ni", dcm, f_ned) / G0_MPS2
    rpm = veh.idle_rpm + np.minimum(veh.rpm_per_mps * v, 2500.0)
    turns = sum(1 for s_turn in route.turns_at_m if s_turn < s[-1])
    events = _truth_events(sc, phases, t, a_long, a_lat)
    return Trajectory(
        t_s=t,
        distance_m=s,
        speed_mps=v,
        heading_rad=heading,
        pitch_rad=pitch,
        roll_rad=roll,
        course_rad=course,
        north_m=north,
        east_m=east,
        alt_m=alt,
        lat_deg=lat,
        lon_deg=lon,
        rate_body_rps=rates,
        specific_force_g=f_body,
        dcm=dcm,
        rpm=rpm,
        route=route,
        v_ned_mps=v_ned,
        turns=turns,
        events=events,
    )


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def integrate_body_rates(
    t_s: np.ndarray, rates_rps: np.ndarray, yaw0: float, pitch0: float, roll0: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Attitude from body rates (FRD, rad/s) by quaternion integration: each step rotates by
    the trapezoid-mean rate times dt (a rotation vector). Returns yaw (unwrapped), pitch and
    roll in radians. Vectorized as a prefix product (log2(N) passes)."""
    mean = 0.5 * (rates_rps[1:] + rates_rps[:-1]) * np.diff(t_s)[:, None]
    angle = np.linalg.norm(mean, axis=1)
    half = 0.5 * angle
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(angle > 0, np.sin(half) / angle, 0.5)
    steps = np.column_stack([np.cos(half), mean * k[:, None]])
    cy, sy = math.cos(yaw0 / 2), math.sin(yaw0 / 2)
    cp, sp = math.cos(pitch0 / 2), math.sin(pitch0 / 2)
    cr, sr = math.cos(roll0 / 2), math.sin(roll0 / 2)
    q0 = np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    q = np.vstack([q0, steps])
    shift = 1
    while shift < len(q):
        q[shift:] = _quat_mul(q[:-shift], q[shift:])
        shift *= 2
    q /= np.linalg.norm(q, axis=1)[:, None]
    w, x, y, z = q.T
    yaw = np.unwrap(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    return yaw, pitch, roll
