import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gyrogate.estimator.angles import (
    angle_diff_deg,
    circular_mean_deg,
    circular_median_deg,
    unwrap_deg,
    wrap180,
    wrap180_scalar,
    wrap360,
    wrap360_scalar,
)

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


@given(finite)
def test_wrap_ranges_and_scalar_versions_agree(a):
    w = wrap360(a)
    assert 0.0 <= w < 360.0
    assert -180.0 <= wrap180(a) < 180.0
    assert abs(angle_diff_deg(wrap360_scalar(a), w)) < 1e-9
    assert abs(angle_diff_deg(wrap180_scalar(a), w)) < 1e-9
    assert 0.0 <= wrap360_scalar(a) < 360.0 and -180.0 <= wrap180_scalar(a) < 180.0
    assert math.isclose(math.cos(math.radians(w)), math.cos(math.radians(a)), abs_tol=1e-6)


def test_tiny_negative_wraps_to_zero_not_360():
    assert wrap360(-1e-15) == 0.0
    assert wrap360_scalar(-1e-15) == 0.0
    assert wrap180(180.0) == -180.0


def test_difference_across_north():
    assert angle_diff_deg(1.0, 359.0) == pytest.approx(2.0)
    assert angle_diff_deg(359.0, 1.0) == pytest.approx(-2.0)
    np.testing.assert_allclose(angle_diff_deg([10.0, 350.0], [350.0, 10.0]), [20.0, -20.0])


def test_nan_propagates():
    assert math.isnan(wrap360(float("nan")))
    assert np.isnan(angle_diff_deg([np.nan, 1.0], 0.0)[0])


def test_unwrap_keeps_continuity_across_nan():
    u = unwrap_deg([350.0, 355.0, np.nan, 5.0, 10.0])
    np.testing.assert_allclose(u[[0, 1, 3, 4]], [350.0, 355.0, 365.0, 370.0])
    assert np.isnan(u[2])


def test_circular_mean_and_median_across_north():
    assert angle_diff_deg(circular_mean_deg([350.0, 10.0]), 0.0) == pytest.approx(0.0, abs=1e-9)
    assert circular_median_deg([355.0, 359.0, 2.0, 3.0, 120.0]) == pytest.approx(2.0)
    assert circular_mean_deg([np.nan, 90.0]) == pytest.approx(90.0)
    assert math.isnan(circular_mean_deg([0.0, 180.0]))
    assert math.isnan(circular_median_deg([]))


@given(st.floats(0, 360, allow_nan=False), st.lists(st.floats(-60, 60), min_size=1, max_size=30))
def test_circular_median_is_shift_equivariant(centre, offsets):
    a = np.array(offsets)
    expected = wrap360(centre + np.median(a))
    got = circular_median_deg(wrap360(centre + a))
    assert abs(angle_diff_deg(got, expected)) < 1e-6
