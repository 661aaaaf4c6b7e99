"""The one retry delay: capped growth, jitter below the nominal value, reset on success."""

import random

import pytest

from gyrogate.backoff import Backoff


def test_delays_grow_by_the_factor_and_never_pass_the_cap() -> None:
    b = Backoff(0.5, 4.0, factor=2.0, jitter=0.5, rng=random.Random(3))
    nominal = [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    for n in nominal:
        d = b.next_delay_s()
        assert 0.5 * n <= d <= n
    assert b.attempts == len(nominal)


def test_reset_starts_again_from_the_initial_delay() -> None:
    b = Backoff(1.0, 60.0, jitter=0.0)
    for _ in range(5):
        b.next_delay_s()
    b.reset()
    assert b.next_delay_s() == 1.0 and b.nominal_s == 2.0


def test_a_zero_initial_delay_still_grows() -> None:
    b = Backoff(0.0, 1.0, jitter=0.0)
    assert [b.next_delay_s() for _ in range(3)] == [0.0, 0.01, 0.02]


@pytest.mark.parametrize(
    "kwargs", [{"initial_s": -1.0}, {"factor": 0.5}, {"jitter": 1.5}, {"max_s": -2.0}]
)
def test_nonsense_is_refused(kwargs: dict) -> None:
    args = {"initial_s": 1.0, "max_s": 10.0} | kwargs
    with pytest.raises(ValueError):
        Backoff(**args)
