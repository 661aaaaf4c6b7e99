import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gyrogate.estimator.median import RunningMedian, running_median

values = st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=1, max_size=200)


@given(values, st.integers(1, 70))
def test_equals_numpy_median_of_each_window(xs, order):
    got = running_median(xs, order)
    x = np.array(xs)
    for i in range(len(x)):
        assert got[i] == np.median(x[max(0, i - order + 1) : i + 1])


def test_order_61_on_a_long_stream_with_ties():
    rng = np.random.default_rng(3)
    x = np.round(rng.normal(size=3000), 1)  # many equal values
    got = running_median(x, 61)
    ref = [np.median(x[max(0, i - 60) : i + 1]) for i in range(len(x))]
    np.testing.assert_array_equal(got, ref)


@given(values, st.integers(1, 20), st.integers(1, 50))
def test_blocks_and_state_round_trip_equal_one_stream(xs, order, cut):
    whole = running_median(xs, order)
    a = RunningMedian(order)
    first = a.push_many(xs[:cut])
    b = RunningMedian(order)
    b.set_state(json.loads(json.dumps(a.get_state())))
    rest = b.push_many(xs[cut:])
    np.testing.assert_array_equal(np.concatenate([first, rest]), whole)


def test_rejects_nan_and_bad_order():
    with pytest.raises(ValueError):
        RunningMedian(5).push(float("nan"))
    with pytest.raises(ValueError):
        RunningMedian(0)


def test_reset_and_empty_median():
    m = RunningMedian(3)
    assert np.isnan(m.median)
    m.push_many([1.0, 5.0, 9.0, 2.0])
    assert len(m) == 3 and m.median == 5.0
    m.reset()
    assert len(m) == 0 and m.push(7.0) == 7.0
