import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gyrogate.estimator.integrate import (
    TrapezoidIntegrator,
    integrate_trapezoid,
    trapezoid_increments,
)


@given(
    st.lists(st.floats(0.001, 0.05), min_size=1, max_size=100),
    st.floats(-50, 50),
    st.floats(-20, 20),
)
def test_exact_on_a_linear_rate_with_irregular_steps(dts, a, b):
    t = np.concatenate([[0.0], np.cumsum(dts)]) + 100.0
    rate = a + b * (t - 100.0)
    got = integrate_trapezoid(rate, t, initial=3.0)
    exact = 3.0 + a * (t - 100.0) + 0.5 * b * (t - 100.0) ** 2
    np.testing.assert_allclose(got, exact, rtol=1e-9, atol=1e-9)


def test_constant_rate_accumulates():
    # The paper's printed eq. (1) (rate difference) would give 0 here; the trapezoid gives 10.
    t = np.linspace(0.0, 1.0, 241)
    assert integrate_trapezoid(np.full(241, 10.0), t)[-1] == pytest.approx(10.0)


def test_gap_and_duplicate_steps_add_nothing():
    t = np.array([0.0, 0.1, 5.0, 5.0, 5.1])
    inc = trapezoid_increments(np.full(5, 2.0), t, max_dt_s=1.0)
    np.testing.assert_allclose(inc, [0.0, 0.2, 0.0, 0.0, 0.2])


def test_multi_column_rates():
    t = np.array([0.0, 1.0, 2.0])
    out = integrate_trapezoid(np.array([[1.0, 2.0], [1.0, 2.0], [3.0, 2.0]]), t)
    np.testing.assert_allclose(out[-1], [3.0, 4.0])


def test_streaming_equals_vectorised_and_survives_a_state_round_trip():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.001, 0.01, 500))
    t[250:] += 3.0  # a gap
    rate = rng.normal(size=500)
    ref = integrate_trapezoid(rate, t, initial=1.0, max_dt_s=1.0)
    a = TrapezoidIntegrator(initial=1.0, max_dt_s=1.0)
    out = [a.step(ti, ri) for ti, ri in zip(t[:300], rate[:300], strict=True)]
    b = TrapezoidIntegrator()
    b.set_state(json.loads(json.dumps(a.get_state())))
    b.max_dt_s = 1.0
    out += [b.step(ti, ri) for ti, ri in zip(t[300:], rate[300:], strict=True)]
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)
    assert b.gaps == 1
