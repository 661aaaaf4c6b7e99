"""The fused estimator on a synthetic drive whose truth is known exactly.

The drive: a car on a flat road at rest for 10 s, then a loop of straights and turns at
8-14 m/s; 100 Hz IMU with a constant (or drifting) gyro bias and white noise, a magnetometer
with a known field, GPS course and speed at 1 Hz.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from gyrogate.estimator.api import EstimatorContext, InvalidStateError, run_method
from gyrogate.estimator.fused import FusedEstimator
from gyrogate.estimator.fused_magcheck import MagMonitor, tilt_compensate
from gyrogate.estimator.fused_params import FusedParams
from gyrogate.records import GpsSeries, ImuSeries

FIELD_H_G = 0.22  # horizontal field, gauss
FIELD_V_G = 0.42  # vertical field (down), gauss
DIP_DEG = math.degrees(math.atan2(FIELD_V_G, FIELD_H_G))


@dataclass
class Drive:
    imu: ImuSeries
    gps: GpsSeries
    heading_deg: np.ndarray  # truth per IMU sample
    bias_dps: np.ndarray  # truth (N, 3)


def make_drive(
    duration_s: float = 300.0,
    rate_hz: float = 100.0,
    bias_dps: tuple[float, float, float] = (0.3, -0.2, 0.5),
    bias_drift_dps_per_s: float = 0.0,
    heading0_deg: float = 350.0,
    declination_deg: float = 0.0,
    mag_loss: tuple[float, float] | None = None,
    gps_loss: tuple[float, float] | None = None,
    gyro_noise_dps: float = 0.1,
    hard_iron_gauss: tuple[float, float, float] = (0.0, 0.0, 0.0),
    gps_latency_s: float = 0.0,
    slip_lever_m: float = 0.0,
    seed: int = 1,
) -> Drive:
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz)
    t = 1000.0 + np.arange(n) / rate_hz
    rel = t - t[0]
    # Speed: rest 10 s, ramp to cruise, gentle variation.
    speed = np.clip((rel - 10.0) * 2.0, 0.0, None)
    speed = np.minimum(speed, 11.0 + 3.0 * np.sin(rel / 23.0))
    # Yaw rate: turns of +-90 deg every 20 s while moving (both directions, so loops close).
    yaw_rate = np.zeros(n)
    phase = (rel - 20.0) % 20.0
    turning = (rel > 20.0) & (phase < 6.0)
    direction = np.where(((rel - 20.0) // 20.0) % 3 == 2, -1.0, 1.0)
    yaw_rate[turning] = 15.0 * direction[turning] * np.sin(np.pi * phase[turning] / 6.0) ** 2 * 2
    heading = heading0_deg + np.concatenate(
        ([0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) / rate_hz))
    )
    psi = np.radians(heading)
    bias = np.array(bias_dps)[None, :] + bias_drift_dps_per_s * rel[:, None]
    gyro = np.column_stack([np.zeros(n), np.zeros(n), yaw_rate]) + bias
    gyro += rng.normal(0.0, gyro_noise_dps, (n, 3))
    along = np.gradient(speed, rel)
    alat = speed * np.radians(yaw_rate)
    accel = np.column_stack([along / 9.80665, alat / 9.80665, -np.ones(n)])
    accel += rng.normal(0.0, 0.01, (n, 3))
    dec = math.radians(declination_deg)
    nx, ny = FIELD_H_G * math.cos(dec), FIELD_H_G * math.sin(dec)
    mag = np.column_stack(
        [
            nx * np.cos(psi) + ny * np.sin(psi),
            -nx * np.sin(psi) + ny * np.cos(psi),
            np.full(n, FIELD_V_G),
        ]
    )
    mag += rng.normal(0.0, 0.002, (n, 3)) + np.array(hard_iron_gauss)
    if mag_loss is not None:
        lost = (rel >= mag_loss[0]) & (rel < mag_loss[1])
        mag[lost] = np.nan
    step = int(rate_hz)
    gi = np.arange(0, n, step)
    gt = t[gi]
    north = np.cumsum(speed * np.cos(psi)) / rate_hz
    east = np.cumsum(speed * np.sin(psi)) / rate_hz
    lat = 42.0 + north[gi] / 111_320.0
    lon = -71.0 + east[gi] / (111_320.0 * math.cos(math.radians(42.0)))
    gspeed = np.abs(speed[gi] + rng.normal(0.0, 0.05, len(gi)))
    # The receiver reports the course of `gps_latency_s` ago, of a point `slip_lever_m` ahead
    # of the rear axle (kinematic side slip lever x yaw rate / speed).
    lagged = np.clip(gi - round(gps_latency_s * rate_hz), 0, None)
    slip = np.degrees(
        np.arctan2(slip_lever_m * np.radians(yaw_rate[lagged]), np.maximum(speed[lagged], 0.1))
    )
    cog = (heading[lagged] + slip + rng.normal(0.0, 0.5, len(gi))) % 360.0
    valid = np.ones(len(gi), dtype=bool)
    if gps_loss is not None:
        rg = gt - t[0]
        valid[(rg >= gps_loss[0]) & (rg < gps_loss[1])] = False
    imu = ImuSeries(t, gyro, accel, mag)
    gps = GpsSeries(gt, lat, lon, gspeed, cog, valid)
    return Drive(imu, gps, heading % 360.0, bias)


def err_deg(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return (est - truth + 180.0) % 360.0 - 180.0


def score(out, drive: Drive, after_s: float = 30.0) -> tuple[float, float]:
    rel = drive.imu.t_s - drive.imu.t_s[0]
    e = err_deg(out.heading_deg, drive.heading_deg)[rel > after_s]
    return float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e)))


def run(drive: Drive, context: EstimatorContext | None = None, block: int = 40, **params):
    est = FusedEstimator(context or EstimatorContext(declination_deg=0.0), **params)
    return est, run_method(est, drive.imu, drive.gps, block_frames=block)


def at(drive: Drive, t_rel_s: float) -> int:
    return int(np.searchsorted(drive.imu.t_s - drive.imu.t_s[0], t_rel_s))


def test_constant_bias_learned_while_driving() -> None:
    # The car stands only the first 10 s; the biases must still be right after 60 s of driving
    # (here: within 0.02 deg/s, i.e. < 1.2 deg per minute of dead reckoning).
    drive = make_drive(duration_s=120.0, bias_dps=(0.3, -0.2, 0.5))
    _, out = run(drive, still_min_s=1e9)  # no zero-rate updates: learned from GPS / tilt
    i = at(drive, 70.0)
    np.testing.assert_allclose(out.bias_dps[i:, 2], 0.5, atol=0.02)
    np.testing.assert_allclose(out.bias_dps[i:, 0], 0.3, atol=0.05)
    np.testing.assert_allclose(out.bias_dps[i:, 1], -0.2, atol=0.05)
    rms, mx = score(out, drive)
    assert rms < 0.3 and mx < 1.0


def test_zero_rate_updates_learn_bias_at_rest() -> None:
    drive = make_drive(duration_s=12.0, bias_dps=(0.3, -0.2, 0.5))
    _, out = run(drive)
    # 10 s at rest: the mean of ~900 samples of 0.1 deg/s noise is good to ~0.005 deg/s.
    np.testing.assert_allclose(out.bias_dps[at(drive, 9.0)], (0.3, -0.2, 0.5), atol=0.01)


def test_zero_rate_updates_held_and_dropped_when_the_car_pulls_away() -> None:
    # At rest until 10 s: the heading filter's zero-rate updates wait zero_rate_hold_s, so
    # those of the last second before the car is seen moving are dropped, not applied.
    drive = make_drive(duration_s=20.0, bias_dps=(0.3, -0.2, 0.5))
    held, out = run(drive)
    at_once, out0 = run(drive, zero_rate_hold_s=0.0)
    counts, counts0 = held.state.counts, at_once.state.counts
    assert counts["zupt"] == counts0["zupt"] > 0
    hold_steps = held.params.zero_rate_hold_s / held.params.update_period_s
    assert hold_steps - 1 <= counts["zupt_dropped"] <= hold_steps + 1
    assert counts0["zupt_dropped"] == 0
    assert not held.state.zupt_held
    # What was applied still learns the bias at rest, 1 s later.
    np.testing.assert_allclose(out.bias_dps[at(drive, 9.0), 2], 0.5, atol=0.01)
    np.testing.assert_allclose(out0.bias_dps[at(drive, 9.0), 2], 0.5, atol=0.01)


def test_state_saved_while_zero_rate_updates_are_held_continues_the_same() -> None:
    drive = make_drive(duration_s=40.0)
    _, ref = run(drive)
    split = 713  # 7.13 s: standing, updates held
    imu, gps = drive.imu, drive.gps
    first = FusedEstimator(EstimatorContext(declination_deg=0.0))
    run_method(first, imu.slice(0, split), gps.between(-np.inf, imu.t_s[split]))
    saved = json.loads(json.dumps(first.get_state(), allow_nan=False))
    # Bounded: the updates of one hold, no more.
    prm = first.params
    assert 1 <= len(saved["zupt_held"]) <= prm.zero_rate_hold_s / prm.update_period_s + 1
    second = FusedEstimator(EstimatorContext(declination_deg=0.0))
    second.set_state(saved)
    rest = run_method(second, imu.slice(split, len(imu)), gps.between(imu.t_s[split], np.inf))
    np.testing.assert_allclose(err_deg(rest.heading_deg, ref.heading_deg[split:]), 0.0, atol=1e-6)
    np.testing.assert_allclose(rest.bias_dps, ref.bias_dps[split:], atol=1e-9)


def test_heading_wraps_across_north() -> None:
    drive = make_drive(duration_s=200.0, heading0_deg=350.0)
    _, out = run(drive)
    assert np.all((out.heading_deg >= 0.0) & (out.heading_deg < 360.0))
    crosses = np.abs(np.diff(drive.heading_deg)) > 180.0
    assert crosses.sum() >= 1  # the truth does cross north
    rms, mx = score(out, drive)
    assert rms < 0.3 and mx < 1.0


def test_magnetometer_loss_handled() -> None:
    drive = make_drive(duration_s=300.0, mag_loss=(40.0, 300.0))
    _, out = run(drive)
    rms, mx = score(out, drive)
    assert np.isfinite(out.heading_deg).all()
    assert rms < 0.3 and mx < 1.0


def test_gps_loss_uncertainty_grows_then_shrinks() -> None:
    drive = make_drive(duration_s=300.0, gps_loss=(120.0, 220.0))
    _, out = run(drive)
    rms, mx = score(out, drive)
    assert rms < 0.5 and mx < 1.5
    sig = out.heading_sigma_deg
    before, late_outage, after = sig[at(drive, 118.0)], sig[at(drive, 218.0)], sig[at(drive, 240.0)]
    assert late_outage > 1.2 * before
    assert after < 0.8 * late_outage
    # The 1-sigma is honest: the error during the outage stays within 3 sigma.
    sl = slice(at(drive, 120.0), at(drive, 220.0))
    err = np.abs(err_deg(out.heading_deg[sl], drive.heading_deg[sl]))
    assert np.all(err < 3.0 * sig[sl])


def test_both_lost_dead_reckons_on_learned_bias() -> None:
    drive = make_drive(duration_s=300.0, mag_loss=(150.0, 300.0), gps_loss=(150.0, 250.0))
    _, out = run(drive)
    sl = slice(at(drive, 150.0), at(drive, 250.0))
    err = np.abs(err_deg(out.heading_deg[sl], drive.heading_deg[sl]))
    # 100 s on the gyro alone: bias error ~0.005 deg/s plus angle random walk.
    assert err.max() < 1.5


def test_declination_learned_when_not_given() -> None:
    drive = make_drive(duration_s=300.0, declination_deg=7.0)
    est, out = run(drive, EstimatorContext(declination_deg=None))
    assert est.declination_deg == pytest.approx(7.0, abs=1.0)
    rms, _ = score(out, drive, after_s=60.0)
    assert rms < 0.5


def test_magnetic_disturbance_rejected() -> None:
    # A strong field from a passing tram while GPS is out: without rejection the compass
    # would pull the heading by tens of degrees.
    drive = make_drive(duration_s=240.0, gps_loss=(150.0, 240.0))
    rel = drive.imu.t_s - drive.imu.t_s[0]
    tram = (rel >= 160.0) & (rel < 190.0)
    drive.imu.mag_gauss[tram] += (0.25, -0.2, 0.1)
    context = EstimatorContext(
        declination_deg=0.0, mag_field_gauss=math.hypot(FIELD_H_G, FIELD_V_G), mag_dip_deg=DIP_DEG
    )
    est, out = run(drive, context)
    sl = slice(at(drive, 150.0), at(drive, 240.0))
    assert np.abs(err_deg(out.heading_deg[sl], drive.heading_deg[sl])).max() < 1.5
    assert est.get_state()["mag"]["disturbed"] > 100


def test_field_off_its_norm_weighs_the_compass_less() -> None:
    prm = FusedParams()
    norm0 = math.hypot(FIELD_H_G, FIELD_V_G)
    mon = MagMonitor(prm, norm0, DIP_DEG)
    assert mon.norm_var_deg2(norm0) == 0.0
    # 2 % off at a 62 deg dip: about 0.02 / cos(dip) rad.
    want = math.degrees(0.02 / math.cos(math.radians(DIP_DEG)))
    assert math.sqrt(mon.norm_var_deg2(norm0 * 1.02)) == pytest.approx(want, rel=1e-9)
    off = MagMonitor(FusedParams(mag_norm_err_weight=0.0), norm0, DIP_DEG)
    assert off.norm_var_deg2(norm0 * 1.02) == 0.0


def test_fading_disturbance_in_the_dark_weighs_the_compass_less() -> None:
    # A disturbance fixed in the world (a tunnel's reinforcement) rising and fading as a sin^2
    # bump over 120 s while GPS is out: its flanks stay under the tolerances for many seconds,
    # and the norm they are off by says how little the compass is then worth.
    drive = make_drive(duration_s=360.0, gps_loss=(150.0, 330.0))
    rel = drive.imu.t_s - drive.imu.t_s[0]
    u = (rel - 170.0) / 120.0
    bump = np.where((u > 0.0) & (u < 1.0), np.sin(np.pi * np.clip(u, 0.0, 1.0)) ** 2, 0.0)
    d_ned = 0.08 * np.array([0.2, 0.9, -0.4])
    psi = np.radians(drive.heading_deg)
    drive.imu.mag_gauss[:, 0] += bump * (d_ned[0] * np.cos(psi) + d_ned[1] * np.sin(psi))
    drive.imu.mag_gauss[:, 1] += bump * (-d_ned[0] * np.sin(psi) + d_ned[1] * np.cos(psi))
    drive.imu.mag_gauss[:, 2] += bump * d_ned[2]
    context = EstimatorContext(
        declination_deg=0.0, mag_field_gauss=math.hypot(FIELD_H_G, FIELD_V_G), mag_dip_deg=DIP_DEG
    )
    sl = slice(at(drive, 150.0), at(drive, 330.0))
    worst = {}
    for name, params in (
        ("now", {}),
        ("before", {"mag_norm_err_weight": 0.0}),
    ):
        _, out = run(drive, context, **params)
        worst[name] = float(np.abs(err_deg(out.heading_deg[sl], drive.heading_deg[sl])).max())
    # Measured: 0.96 deg, and 1.23 deg with the compass weighed as before.
    assert worst["now"] < 1.1, worst
    assert worst["now"] < 0.85 * worst["before"], worst


@pytest.mark.parametrize("block", [1, 7, 40, 333])
def test_blocks_equal_samples(block: int) -> None:
    drive = make_drive(duration_s=40.0, rate_hz=50.0, gps_loss=(30.0, 35.0), mag_loss=(20.0, 22.0))
    _, ref = run(drive, block=1000)
    _, out = run(drive, block=block)
    for name in ("heading_deg", "pitch_deg", "roll_deg", "bias_dps", "heading_sigma_deg"):
        np.testing.assert_allclose(getattr(out, name), getattr(ref, name), rtol=0, atol=1e-9)


def test_state_restore_continues_seamlessly() -> None:
    # Split inside a magnetometer dropout, so lost rows sit in the saved sample buffer.
    drive = make_drive(duration_s=200.0, mag_loss=(95.0, 105.0))
    _, ref = run(drive)
    split = 10013  # 100.13 s: between two filter updates, mid-block
    first = FusedEstimator(EstimatorContext(declination_deg=0.0))
    imu, gps = drive.imu, drive.gps
    run_method(first, imu.slice(0, split), gps.between(-np.inf, imu.t_s[split]))
    saved = json.loads(json.dumps(first.get_state(), allow_nan=False))
    second = FusedEstimator(EstimatorContext(declination_deg=0.0))
    second.set_state(saved)
    rest = imu.slice(split, len(imu))
    parts = []
    for start in range(0, len(rest), 40):
        block = rest.slice(start, start + 40)
        stop = rest.t_s[start + 40] if start + 40 < len(rest) else np.inf
        parts.append(second.update(block, gps.between(block.t_s[0], stop)))
    out = np.concatenate([p.heading_deg for p in parts])
    np.testing.assert_allclose(err_deg(out, ref.heading_deg[split:]), 0.0, atol=1e-6)


def test_state_of_other_version_refused() -> None:
    est = FusedEstimator(EstimatorContext())
    state = est.get_state()
    state["version"] = 999
    with pytest.raises(ValueError):
        FusedEstimator(EstimatorContext()).set_state(state)


def _learned_state() -> dict:
    drive = make_drive(duration_s=60.0, mag_loss=(20.0, 30.0))
    est = FusedEstimator(EstimatorContext(declination_deg=0.0))
    run_method(est, drive.imu.slice(0, 2501), drive.gps.between(-np.inf, drive.imu.t_s[2501]))
    return json.loads(json.dumps(est.get_state(), allow_nan=False))


def _set(state: dict, path: str, value) -> None:
    *parents, last = path.split(".")
    for p in parents:
        state = state[int(p)] if isinstance(state, list) else state[p]
    if isinstance(state, list):
        state[int(last)] = value
    else:
        state[last] = value


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("tilt_x.0", math.nan),
        ("tilt_x", [0.0, 0.0, 0.0]),
        ("heading_p.0.0", 1e308),
        ("heading_x.1", math.inf),
        ("heading_p.2.2", -1.0),
        ("g_prev", "abc"),
        ("mag.ref_dip", 1e308),
        ("magcal.P", [[1.0] * 5] * 6),
        ("hist", [[1.0, 2.0, 3.0]]),
        ("buf.0.0", None),
        ("pending", [[1.0, 2.0]]),
        ("zupt_held", [[1.0, 2.0, 3.0]]),
        ("zupt_held", [[1.0, math.nan, 0.0, 10.0]]),
        ("cog_held", [[1.0, 2.0]]),
        ("cog_held", [[1.0, math.nan, 90.0]]),
        ("t_reject0", 1e308),
        ("t_cog_seen", "soon"),
        ("counts.zupt", -1),
        ("started", "yes"),
    ],
)
def test_bad_state_is_refused_before_any_of_it_is_used(path: str, value) -> None:
    good = _learned_state()
    bad = json.loads(json.dumps(good))
    if path == "buf.0.0" and not bad["buf"]:
        bad["buf"] = [[None] * 11]
    else:
        _set(bad, path, value)
    est = FusedEstimator(EstimatorContext(declination_deg=0.0))
    before = json.dumps(est.get_state())
    field = [p for p in path.split(".") if not p.isdigit()][-1]
    with pytest.raises(InvalidStateError, match=field):
        est.set_state(bad)
    assert json.dumps(est.get_state()) == before  # nothing of it was applied
    est.set_state(good)  # and the good one still is


def test_bad_state_missing_field_is_refused() -> None:
    state = _learned_state()
    del state["heading_x"]
    with pytest.raises(InvalidStateError, match="heading_x: missing"):
        FusedEstimator(EstimatorContext()).set_state(state)


def test_tilt_compensation_hand_computed() -> None:
    # Level, x pointing east: the horizontal field lies along -y.
    hdg, norm, dip = tilt_compensate((0.0, -0.2, 0.4), 0.0, 0.0)
    assert hdg == pytest.approx(90.0)
    assert norm == pytest.approx(math.hypot(0.2, 0.4))
    assert dip == pytest.approx(math.degrees(math.atan2(0.4, 0.2)))
    # Nose 30 deg up facing north: the body sees the field rotated about y.
    p = math.radians(30.0)
    bx, bz = 0.2 * math.cos(p) - 0.4 * math.sin(p), 0.2 * math.sin(p) + 0.4 * math.cos(p)
    hdg, _, dip = tilt_compensate((bx, 0.0, bz), 0.0, 30.0)
    assert hdg == pytest.approx(0.0, abs=1e-9)
    assert dip == pytest.approx(math.degrees(math.atan2(0.4, 0.2)))


def test_empty_block_and_unknown_parameter() -> None:
    est = FusedEstimator(EstimatorContext())
    z = np.zeros(0)
    out = est.update(
        ImuSeries(z, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))), GpsSeries.empty()
    )
    assert len(out) == 0
    with pytest.raises(ValueError):
        FusedEstimator(EstimatorContext(), no_such_parameter=1.0)


def test_hard_iron_learned_online_and_compass_used() -> None:
    # 0.06 gauss of hard iron against a 0.22 gauss horizontal field: the raw compass errs by up
    # to ~20 deg with heading. Learned while GPS holds the heading, it then carries a GPS outage.
    hard = (0.06, -0.04, 0.03)
    drive = make_drive(duration_s=400.0, hard_iron_gauss=hard, gps_loss=(300.0, 400.0))
    context = EstimatorContext(
        declination_deg=0.0, mag_field_gauss=math.hypot(FIELD_H_G, FIELD_V_G), mag_dip_deg=DIP_DEG
    )
    est, out = run(drive, context)
    learned = est.get_state()["hard_iron_gauss"]
    np.testing.assert_allclose(learned[:2], hard[:2], atol=0.005)
    assert learned[2] == pytest.approx(hard[2], abs=0.01)
    assert est.get_state()["mag"]["accepted"] > 1000
    rms, mx = score(out, drive)
    assert rms < 0.3 and mx < 1.0


def test_gap_in_samples_opens_uncertainty_without_a_jump() -> None:
    # The box is off for 5 s while the car drives (no IMU, no GPS, compass lost all along):
    # a trapezoid over the gap would integrate 5 s of rotation from two samples.
    drive = make_drive(duration_s=80.0, mag_loss=(0.0, 80.0))
    rel = drive.imu.t_s - drive.imu.t_s[0]
    imu = drive.imu
    keep = (rel < 60.5) | (rel >= 65.5)
    cut = ImuSeries(imu.t_s[keep], imu.gyro_dps[keep], imu.accel_g[keep], imu.mag_gauss[keep])
    grel = drive.gps.t_s - drive.imu.t_s[0]
    g = drive.gps
    gk = (grel < 60.5) | (grel >= 65.5)
    gps = GpsSeries(
        g.t_s[gk], g.lat_deg[gk], g.lon_deg[gk], g.speed_mps[gk], g.cog_deg[gk], g.valid[gk]
    )
    est = FusedEstimator(EstimatorContext(declination_deg=0.0))
    out = run_method(est, cut, gps)
    assert est.counts["gaps"] == 1
    i = int(np.searchsorted(cut.t_s - cut.t_s[0], 62.0))
    assert out.heading_sigma_deg[i + 15] > 10.0 > out.heading_sigma_deg[i - 1]
    assert abs(err_deg(out.heading_deg[i + 15], out.heading_deg[i - 1])) < 1.0


def test_reversing_course_does_not_turn_the_heading_round() -> None:
    # 10 s of GPS course pointing backwards (the car reversing at speed) after 100 s of driving.
    drive = make_drive(duration_s=160.0)
    grel = drive.gps.t_s - drive.imu.t_s[0]
    back = (grel >= 100.0) & (grel < 110.0)
    drive.gps.cog_deg[back] = (drive.gps.cog_deg[back] + 180.0) % 360.0
    est, out = run(drive)
    assert est.counts["cog_reverse"] >= 9
    rms, mx = score(out, drive)
    assert rms < 0.3 and mx < 1.0


def test_sample_clock_reset_keeps_what_was_learned() -> None:
    drive = make_drive(duration_s=120.0, bias_dps=(0.3, -0.2, 0.5))
    est, _ = run(drive)
    bias = est.gyro_bias_dps
    # The same drive again on a clock that restarted from zero.
    imu, gps = drive.imu, drive.gps
    shifted = ImuSeries(imu.t_s - imu.t_s[0], imu.gyro_dps, imu.accel_g, imu.mag_gauss)
    gshift = GpsSeries(
        gps.t_s - imu.t_s[0], gps.lat_deg, gps.lon_deg, gps.speed_mps, gps.cog_deg, gps.valid
    )
    out = run_method(est, shifted, gshift)
    assert est.counts["clock_resets"] == 1
    np.testing.assert_allclose(est.gyro_bias_dps, bias, atol=0.02)
    rms, mx = score(out, drive)
    assert rms < 0.3 and mx < 1.0


def test_gps_latency_and_side_slip_learned_from_turns() -> None:
    drive = make_drive(duration_s=400.0, gps_latency_s=0.4, slip_lever_m=1.5)
    est, out = run(drive)
    state = est.get_state()
    assert state["gps_latency_s"] == pytest.approx(0.4, abs=0.08)
    assert state["slip_lever_m"] == pytest.approx(1.5, abs=0.5)
    rms, mx = score(out, drive, after_s=100.0)
    assert rms < 0.3 and mx < 1.0


def test_bad_input_rows_do_not_crash_or_poison_the_output() -> None:
    drive = make_drive(duration_s=120.0)
    rng = np.random.default_rng(5)
    n = len(drive.imu)
    for arr in (drive.imu.gyro_dps, drive.imu.accel_g, drive.imu.mag_gauss):
        arr[rng.choice(n, 50, replace=False)] = np.nan
    g = drive.gps
    bad = rng.choice(len(g), 10, replace=False)
    g.cog_deg[bad[:5]] = np.nan
    g.speed_mps[bad[5:]] = np.nan
    _, out = run(drive)
    for name in ("heading_deg", "pitch_deg", "roll_deg", "bias_dps", "heading_sigma_deg"):
        assert np.isfinite(getattr(out, name)).all(), name
    rms, mx = score(out, drive)
    assert rms < 0.3 and mx < 1.0


def _cut_imu(drive: Drive, start_s: float, stop_s: float) -> tuple[ImuSeries, np.ndarray]:
    rel = drive.imu.t_s - drive.imu.t_s[0]
    keep = (rel < start_s) | (rel >= stop_s)
    imu = drive.imu
    cut = ImuSeries(imu.t_s[keep], imu.gyro_dps[keep], imu.accel_g[keep], imu.mag_gauss[keep])
    return cut, keep


@pytest.mark.parametrize("gps_dark", [True, False])
def test_hole_during_a_turn_sigma_covers_the_error(gps_dark: bool) -> None:
    # 8 s without IMU samples across a 90 deg turn (100-106 s). GPS dark from 95 to 160 s with
    # the compass on, or GPS back right after the hole with no compass: either way the sigma
    # must cover the error at every sample after the hole, and the next reference taken.
    if gps_dark:
        drive = make_drive(duration_s=170.0, gps_loss=(95.0, 160.0))
    else:
        drive = make_drive(duration_s=170.0, mag_loss=(0.0, 170.0))
    cut, keep = _cut_imu(drive, 99.0, 107.0)
    est = FusedEstimator(EstimatorContext(declination_deg=0.0))
    out = run_method(est, cut, drive.gps)
    err = err_deg(out.heading_deg, drive.heading_deg[keep])
    rel = cut.t_s - cut.t_s[0]
    after = rel >= 107.0
    assert np.abs(err[after][:5]).min() > 45.0  # the turn was missed: nothing measured it
    assert np.all(np.abs(err[after]) <= 3.0 * out.heading_sigma_deg[after])
    assert out.heading_sigma_deg[after][0] > 90.0  # up to 30 deg/s x 8 s: the whole circle
    settled = rel >= 112.0
    assert np.abs(err[settled & (rel < 160.0)]).max() < 5.0
    if not gps_dark:
        # The first course after the hole is taken, not gated out: no more rejections than the
        # same drive without a hole has.
        whole = FusedEstimator(EstimatorContext(declination_deg=0.0))
        run_method(whole, drive.imu, drive.gps)
        assert est.counts["cog_rejected"] <= whole.counts["cog_rejected"]
        assert np.abs(err[rel >= 109.0][:100]).max() < 5.0


def test_multipath_burst_does_not_pull_the_heading_onto_the_reflected_course() -> None:
    # 8 s of course 35 deg off (a reflection off the buildings, a smooth bump), no compass:
    # the rejected courses must not reopen the heading and let the burst in.
    drive = make_drive(duration_s=200.0, mag_loss=(0.0, 200.0))
    rel = drive.gps.t_s - drive.imu.t_s[0]
    burst = (rel >= 150.0) & (rel < 158.0)
    drive.gps.cog_deg[burst] += 35.0 * np.sin(np.pi * (rel[burst] - 150.0) / 8.0) ** 2
    drive.gps.cog_deg[:] %= 360.0
    est, out = run(drive)
    after = (drive.imu.t_s - drive.imu.t_s[0]) >= 140.0
    err = err_deg(out.heading_deg, drive.heading_deg)[after]
    assert np.abs(err).max() < 2.0
    assert est.counts["cog_rejected"] >= 4


def test_a_burst_just_before_a_dark_minute_leaves_the_bias_alone() -> None:
    # A 6 s multipath burst peaking 8 deg off, then 60 s without GPS or compass: the peak is
    # rejected, and its flanks (a few degrees, inside the gate) go with it, so the dark minute
    # is dead-reckoned on the bias learned before the burst.
    def dark_max_deg(margin_s: float) -> float:
        drive = make_drive(
            duration_s=240.0, mag_loss=(0.0, 240.0), gps_loss=(156.0, 216.0), gyro_noise_dps=0.02
        )
        rel = drive.gps.t_s - drive.imu.t_s[0]
        burst = (rel >= 150.0) & (rel < 156.0)
        drive.gps.cog_deg[burst] += 8.0 * np.sin(np.pi * (rel[burst] - 150.0) / 6.0) ** 2
        drive.gps.cog_deg[:] %= 360.0
        est, out = run(drive, cog_burst_margin_s=margin_s)
        assert est.counts["cog_rejected"] >= 1
        assert (est.counts["cog_near_rejected"] > 0) == (margin_s > 0.0)
        r = drive.imu.t_s - drive.imu.t_s[0]
        dark = (r >= 156.0) & (r < 216.0)
        return float(np.abs(err_deg(out.heading_deg, drive.heading_deg)[dark]).max())

    held = dark_max_deg(1.0)  # the default
    assert held < 0.3  # 0.18: as without the burst
    assert dark_max_deg(0.0) > held + 0.2  # 0.55: the flanks taken pulled the z bias


def test_one_fix_missing_at_1_hz_is_not_gps_lost() -> None:
    # The record policy saves a record on "GPS lost" and "regained". With courses held
    # cog_burst_margin_s, one fix missing at 1 Hz leaves the last course taken ~3 s old,
    # past gps_timeout_s (2.5 s): gps_ok allows for the hold.
    drive = make_drive(duration_s=200.0)
    rel = drive.gps.t_s - drive.imu.t_s[0]
    drive.gps.valid[np.flatnonzero(rel >= 120.0)[0]] = False
    est = FusedEstimator(EstimatorContext(declination_deg=0.0))
    imu, gps = drive.imu, drive.gps
    ok, oldest_s = [], 0.0
    for start in range(0, len(imu), 40):
        block = imu.slice(start, start + 40)
        t_stop = imu.t_s[start + 40] if start + 40 < len(imu) else math.inf
        est.update(block, gps.between(block.t_s[0] if start else -math.inf, t_stop))
        if 60.0 <= block.t_s[-1] - imu.t_s[0] <= 190.0:
            ok.append(est.gps_ok)
            oldest_s = max(oldest_s, est.state.t_prev - est.state.t_cog)
    assert est.counts["no_fix"] == 1
    assert oldest_s > est.params.gps_timeout_s  # what the timeout alone would call lost
    assert all(ok)


def test_rejections_either_side_of_a_stop_do_not_reopen_the_heading() -> None:
    # Four courses 20 deg off just before a stop (rejected), 25 s stopped (no course), then
    # the low-speed course of pulling away 30 deg off twice. Counted from the last course
    # taken, the fifth rejection "lasted" 30 s and reopened the heading, the next biased
    # course was taken in full, and the good ones after it were rejected as contradicting
    # it: 30 deg off for 15 s (long60 tuning seed 9 did this just before a dark window).
    drive = make_drive(duration_s=220.0, mag_loss=(0.0, 220.0))
    rel = drive.gps.t_s - drive.imu.t_s[0]
    before = (rel >= 150.0) & (rel < 154.0)
    stopped = (rel >= 154.0) & (rel < 179.0)
    pulling_away = (rel >= 179.0) & (rel < 181.0)
    drive.gps.cog_deg[before] += 20.0
    drive.gps.speed_mps[stopped] = 0.5
    drive.gps.cog_deg[pulling_away] += 30.0
    drive.gps.cog_deg[:] %= 360.0
    est, out = run(drive)
    assert est.counts["cog_rejected"] >= 6
    after = (drive.imu.t_s - drive.imu.t_s[0]) >= 140.0
    err = err_deg(out.heading_deg, drive.heading_deg)[after]
    assert np.abs(err).max() < 2.0


def test_a_stalled_fix_repeated_after_a_turn_is_not_taken_as_the_course() -> None:
    # The receiver's solution stalls for 8 s from the start of a turn: every fix repeats the
    # last one (speed and course to the bit), stamped anew, while the car turns 90 deg.
    drive = make_drive(duration_s=160.0, gyro_noise_dps=0.02)
    grel = drive.gps.t_s - drive.imu.t_s[0]
    stalled = np.flatnonzero((grel >= 100.0) & (grel < 108.0))
    first = stalled[0] - 1
    drive.gps.cog_deg[stalled] = drive.gps.cog_deg[first]
    drive.gps.speed_mps[stalled] = drive.gps.speed_mps[first]
    est, out = run(drive)
    assert est.counts["gps_repeated"] == len(stalled)
    # 0.14 / 0.32 deg; taking the repeats as courses gives 0.25 / 0.66 (the gate catches some).
    rms, mx = score(out, drive)
    assert rms < 0.2 and mx < 0.45
