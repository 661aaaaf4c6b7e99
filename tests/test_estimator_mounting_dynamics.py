"""The mounting learner on a car's own dynamics, fed directly (no simulator): what a steady
drive over rolling grades shows to the learner must neither be taken for a knock nor keep it
from learning, whatever the GPS rate.

The car drives straight at 12 m/s with speed-ups and brakes of 1 m/s^2, its pitch following
the grade (+-1.5 deg, a 60 s wave); the IMU sits turned 30 deg about down and upside down.
"""

from __future__ import annotations

import math

import numpy as np

from gyrogate.estimator.mounting import (
    MountingLearner,
    rotation_angle_deg,
    rotation_from_rpy,
)

G = 9.80665
STEP_S = 0.2  # the fused estimator's filter update period
MOUNT = rotation_from_rpy(180.0, 0.0, 30.0)


def _speed_accel(t: float) -> tuple[float, float]:
    """A 50 s cycle: 5 s at +1 m/s^2, 20 s steady, 5 s at -1 m/s^2, 20 s steady."""
    u = t % 50.0
    if u < 5.0:
        return 12.0 + u, 1.0
    if u < 25.0:
        return 17.0, 0.0
    if u < 30.0:
        return 17.0 - (u - 25.0), -1.0
    return 12.0, 0.0


def _force_sensor(t: float, accel: float) -> np.ndarray:
    pitch = math.radians(1.5 * math.sin(2.0 * math.pi * t / 60.0))
    f_car = np.array([accel / G + math.sin(pitch), 0.0, -math.cos(pitch)])
    return np.asarray(MOUNT.T @ f_car)


def _drive(
    learner: MountingLearner,
    t0: float,
    t1: float,
    gps_hz: float,
    speed_noise_mps: float,
    rng: np.random.Generator,
    steady: bool = False,
    latency_s: float = 0.21,
) -> int:
    """Feed the learner as the fused estimator does (an update's means, then the fixes that
    arrived in it); returns how often it found the mounting changed."""
    changes = 0
    gps_dt = 1.0 / gps_hz
    next_fix = math.ceil(t0 / gps_dt) * gps_dt
    for k in range(round(t0 / STEP_S), round(t1 / STEP_S)):
        t = (k + 1) * STEP_S
        a = 0.0 if steady else _speed_accel(t)[1]
        f = _force_sensor(t, a) + rng.normal(0.0, 0.002, 3)
        changes += learner.observe(t, STEP_S, f, rng.normal(0.0, 0.05, 3), False, a)
        while next_fix <= t + 1e-9:
            v_fix = (12.0 if steady else _speed_accel(next_fix)[0]) + rng.normal(
                0.0, speed_noise_mps
            )
            changes += learner.fix(next_fix, v_fix, latency_s)
            next_fix += gps_dt
    return changes


def test_a_5_hz_receiver_s_speeds_learn_the_mounting() -> None:
    # A 5 Hz receiver's consecutive fixes are one filter update apart: the learner takes
    # several to a stretch (fit_span_min_s) instead of finding too few updates between them.
    learner = MountingLearner()
    rng = np.random.default_rng(1)
    assert _drive(learner, 0.0, 600.0, 5.0, 0.05, rng) == 0
    assert learner.learned, (learner.fits, learner.sigmas_deg())
    r = learner.rotation()
    assert r is not None
    assert rotation_angle_deg(r, MOUNT) < 1.5  # the 1 deg road camber prior included


def test_noisy_speeds_on_a_rolling_grade_are_not_a_knock() -> None:
    # Learned on a 1 Hz receiver, then three minutes at a steady speed over the grade's waves
    # with the speed noisy (multipath): the speed's changes look like accelerations of up to
    # 1 m/s^2 that the IMU does not see, its force moving with the grade alone.
    learner = MountingLearner()
    rng = np.random.default_rng(2)
    assert _drive(learner, 0.0, 600.0, 1.0, 0.05, rng) == 0
    assert learner.learned
    assert _drive(learner, 600.0, 780.0, 1.0, 0.4, rng, steady=True) == 0
    assert learner.changes == 0
    assert learner.learned
