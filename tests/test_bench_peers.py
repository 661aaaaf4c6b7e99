"""Peer adapters: frame conventions, units, declination and magnetometer loss on an exact drive.

A car turning on the spot (no centripetal acceleration, so tilt is exact) must give every peer
the true heading to within the integration step; an ENU/NED mix-up, a sign error, a quaternion
taken the wrong way round or a declination added with the wrong sign shows as tens of degrees.
"""

import numpy as np
import pytest

from gyrogate.bench.peers import (
    PEERS,
    PeerOptions,
    attitude_from_ned_matrix,
    fusion_settings,
    peer_available,
    quat_to_matrix,
    run_peer,
)
from gyrogate.bench.synthetic import clean_drive
from gyrogate.estimator.angles import angle_diff_deg

# One step of a 5-15 deg/s turn at 100 Hz: left-point truth against each filter's integrator.
STEP_TOL_DEG = 0.3


def _peers():
    return [
        pytest.param(
            n, marks=pytest.mark.skipif(not peer_available(n), reason="bench extra missing")
        )
        for n in PEERS
        if not PEERS[n].gps_aided
    ]


def _errors(name, drive, **opts):
    h = run_peer(
        name, drive.imu, PeerOptions(declination_deg=drive.declination_deg, gyro_range_dps=300)
    )
    err = np.asarray(angle_diff_deg(h.heading_deg, drive.truth_heading_deg))
    settled = drive.imu.t_s > 5.0
    return err[settled], h


@pytest.mark.parametrize("name", _peers())
def test_turning_on_the_spot_gives_the_true_heading(name):
    # Starts at 340 deg and turns right through north: also checks the wrap at 0/360.
    drive = clean_drive(
        duration_s=60.0,
        speed_mps=0.0,
        initial_heading_deg=340.0,
        turns=((10.0, 15.0, 12.0), (30.0, -10.0, 18.0)),
    )
    assert drive.truth_heading_deg.min() < 5 and drive.truth_heading_deg.max() > 355
    err, h = _errors(name, drive)
    assert np.abs(err).max() < STEP_TOL_DEG
    assert np.all((h.heading_deg >= 0) & (h.heading_deg < 360))
    assert np.abs(h.pitch_deg).max() < 0.1 and np.abs(h.roll_deg).max() < 0.1


@pytest.mark.parametrize("name", _peers())
@pytest.mark.parametrize("declination_deg", [-14.0, 25.0])
def test_declination_is_added_east_positive(name, declination_deg):
    drive = clean_drive(duration_s=30.0, speed_mps=0.0, declination_deg=declination_deg)
    err, _ = _errors(name, drive)
    assert np.abs(err).max() < STEP_TOL_DEG


@pytest.mark.parametrize("name", _peers())
def test_magnetometer_loss_keeps_the_gyro_heading(name):
    drive = clean_drive(duration_s=60.0, speed_mps=0.0, turns=((20.0, 10.0, 20.0),))
    drive.imu.mag_gauss[1500:5000] = np.nan  # lost through the whole turn
    err, _ = _errors(name, drive)
    assert np.abs(err).max() < STEP_TOL_DEG


def test_quaternion_and_heading_hand_case():
    # 90 deg about NED down: body x points east, heading 90; plus a 10 deg declination.
    half = np.radians(45.0)
    r = quat_to_matrix(np.array([[np.cos(half), 0.0, 0.0, np.sin(half)]]))
    assert r[0] @ [1, 0, 0] == pytest.approx([0, 1, 0], abs=1e-12)
    heading, pitch, roll = attitude_from_ned_matrix(r, 10.0)
    assert heading[0] == pytest.approx(100.0)
    assert pitch[0] == pytest.approx(0.0, abs=1e-9) and roll[0] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.skipif(not peer_available("fusion"), reason="bench extra missing")
def test_fusion_settings_are_the_readme_recommendation():
    import imufusion

    s = fusion_settings(240.0, 300.0)
    assert s.convention == imufusion.CONVENTION_NED
    assert (s.gain, s.acceleration_rejection, s.magnetic_rejection) == pytest.approx(
        (0.5, 10.0, 10.0)
    )
    assert (s.sample_rate, s.gyroscope_range, s.rejection_timeout) == pytest.approx(
        (240.0, 300.0, 5.0)
    )


@pytest.mark.skipif(not peer_available("pyins"), reason="bench extra missing")
def test_pyins_starts_at_the_first_fast_fix_and_follows_the_turns():
    # 12 m/s with two turns; GPS 1 Hz exact. The INS has no magnetometer: NaN until the first
    # fix above 5 m/s, then the GPS course, then its own integration with GPS and the
    # non-holonomic constraint.
    drive = clean_drive(
        duration_s=80.0, speed_mps=12.0, initial_heading_deg=30.0, turns=((20.0, 8.0, 10.0),)
    )
    gps = drive.gps
    # At rest for 10 s, then accelerating at 2.4 m/s^2: 7.2 m/s at 13 s is the first fix > 5 m/s.
    assert gps.speed_mps[12] < 5.0 < gps.speed_mps[13]
    h = run_peer("pyins", drive.imu, PeerOptions(declination_deg=0.0, gps=gps))
    t_start = gps.t_s[13]
    assert np.isnan(h.heading_deg[drive.imu.t_s < t_start]).all()
    after = drive.imu.t_s > t_start + 5.0
    err = np.asarray(angle_diff_deg(h.heading_deg[after], drive.truth_heading_deg[after]))
    assert np.abs(err).max() < 1.0
    assert np.isfinite(h.heading_sigma_deg[after]).all()


@pytest.mark.skipif(not peer_available("pyins"), reason="bench extra missing")
def test_pyins_without_gps_reports_nothing():
    drive = clean_drive(duration_s=20.0, speed_mps=12.0)
    h = run_peer("pyins", drive.imu, PeerOptions(declination_deg=0.0, gps=None))
    assert np.isnan(h.heading_deg).all()
    assert PEERS["pyins"].gps_aided and not PEERS["vqf"].gps_aided
