import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gyrogate.estimator.compass import (
    apply_mag_calibration,
    compass_heading_deg,
    field_norm_dip,
    level_field,
    magnetic_heading_rad,
)

S2 = math.sqrt(2.0) / 2.0


def body_field(field_ned, heading_deg, pitch_deg, roll_deg):
    """Body FRD field of a NED field for ZYX Euler angles: m_b = Rx^T Ry^T Rz^T m_n."""
    psi, th, ph = np.deg2rad([heading_deg, pitch_deg, roll_deg])
    rz = np.array(
        [[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]]
    )
    ry = np.array([[math.cos(th), 0, math.sin(th)], [0, 1, 0], [-math.sin(th), 0, math.cos(th)]])
    rx = np.array([[1, 0, 0], [0, math.cos(ph), -math.sin(ph)], [0, math.sin(ph), math.cos(ph)]])
    return (rz @ ry @ rx).T @ np.asarray(field_ned)


def test_hand_computed_case():
    # pitch 30, roll 45, m = (0.3, -0.1, 0.4):
    # X_H = 0.3 cos30 + (-0.1 sin45 + 0.4 cos45) sin30 = 0.15 sqrt3 + 0.15 sqrt2/2 = 0.3658736
    # Y_H = -0.1 cos45 - 0.4 sin45 = -0.25 sqrt2 = -0.3535534
    # heading = atan2(-Y_H, X_H) = 44.0189 deg; plus 4.5 deg declination = 48.5189
    m = [0.3, -0.1, 0.4]
    xh, yh, _ = level_field(m, 30.0, 45.0)
    assert xh == pytest.approx(0.15 * math.sqrt(3) + 0.15 * S2, abs=1e-12)
    assert yh == pytest.approx(-0.25 * math.sqrt(2), abs=1e-12)
    assert compass_heading_deg(m, 30.0, 45.0) == pytest.approx(44.018901, abs=1e-5)
    assert compass_heading_deg(m, 30.0, 45.0, declination_deg=4.5) == pytest.approx(
        48.518901, abs=1e-5
    )


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        ((0.2, 0.0, 0.4), 0.0),
        ((0.0, -0.2, 0.4), 90.0),
        ((-0.2, 0.0, 0.4), 180.0),
        ((0.0, 0.2, 0.4), 270.0),
    ],
)
def test_level_cardinal_points(body, expected):
    # Facing east, the north-pointing field lies along the body's -y (y points south).
    got = float(compass_heading_deg(body, 0.0, 0.0))
    assert abs((got - expected + 180.0) % 360.0 - 180.0) < 1e-9


@given(st.floats(0, 359.99), st.floats(-40, 40), st.floats(-60, 60), st.floats(-20, 20))
def test_recovers_heading_of_any_tilted_attitude(heading, pitch, roll, decl):
    field = [0.2409, 0.0182, 0.4101]  # Sofia: magnetic north is 4.32 deg east of true north
    mag_decl = math.degrees(math.atan2(field[1], field[0]))
    m = body_field(field, heading, pitch, roll)
    got = float(compass_heading_deg(m, pitch, roll, declination_deg=mag_decl))
    assert abs((got - heading + 180.0) % 360.0 - 180.0) < 1e-6
    sr, cr = math.sin(math.radians(roll)), math.cos(math.radians(roll))
    sp, cp = math.sin(math.radians(pitch)), math.cos(math.radians(pitch))
    scalar = math.degrees(magnetic_heading_rad(*m, sr, cr, sp, cp)) + mag_decl
    assert abs((scalar - heading + 180.0) % 360.0 - 180.0) < 1e-6


def test_norm_and_dip_of_a_tilted_sensor():
    field = np.array([0.2409, 0.0182, 0.4101])
    m = body_field(field, 123.0, 7.0, -12.0)
    norm, dip = field_norm_dip(m, 7.0, -12.0)
    assert norm == pytest.approx(np.linalg.norm(field), rel=1e-12)
    assert dip == pytest.approx(math.degrees(math.atan2(0.4101, math.hypot(0.2409, 0.0182))))


def test_vectorised_with_lost_rows():
    m = np.array([[0.2, 0.0, 0.4], [np.nan, np.nan, np.nan], [0.0, -0.2, 0.4]])
    h = compass_heading_deg(m, np.zeros(3), np.zeros(3))
    assert h[0] == pytest.approx(0.0) and np.isnan(h[1]) and h[2] == pytest.approx(90.0)
    assert np.isnan(field_norm_dip(m, 0.0, 0.0)[0][1])


def test_calibration_is_soft_iron_times_offset_removed():
    h = np.array([0.05, -0.02, 0.01])
    s = np.array([[1.1, 0.02, 0.0], [0.02, 0.95, 0.01], [0.0, 0.01, 1.0]])
    m = np.array([[0.3, 0.1, 0.4], [np.nan, np.nan, np.nan]])
    got = apply_mag_calibration(m, h, s)
    np.testing.assert_allclose(got[0], s @ (m[0] - h))
    assert np.isnan(got[1]).all()
