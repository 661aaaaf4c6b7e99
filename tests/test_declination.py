from datetime import UTC, datetime

import pytest

from gyrogate.estimator.declination import decimal_year, earth_field


def unix(*args):
    return datetime(*args, tzinfo=UTC).timestamp()


def test_sofia_in_2013_matches_the_papers_declination():
    # The paper (ICEST 2013) uses +4 deg 20' for Sofia.
    f = earth_field(42.6977, 23.3219, 550.0, unix(2013, 5, 1))
    assert f.model == "WMM_2010"
    assert f.declination_deg == pytest.approx(4 + 20 / 60, abs=0.15)
    assert f.dip_deg == pytest.approx(59.8, abs=0.5)
    assert f.total_gauss == pytest.approx(0.474, abs=0.005)


def test_boston_2024_is_west():
    f = earth_field(42.337, -71.089, 10.0, unix(2024, 3, 24))
    assert f.model == "WMM_2020"
    assert -15.5 < f.declination_deg < -13.0


def test_dates_past_the_newest_model_extrapolate_it():
    f = earth_field(42.6977, 23.3219, 550.0, unix(2031, 6, 1))
    assert f.model == "WMM_2025"
    assert 5.0 < f.declination_deg < 7.5


def test_decimal_year_and_bad_positions():
    assert decimal_year(unix(2020, 1, 1)) == 2020.0
    assert decimal_year(unix(2021, 7, 2, 12)) == pytest.approx(2021.5, abs=1e-3)
    with pytest.raises(ValueError, match="not on the Earth"):
        earth_field(95.0, 0.0, 0.0, unix(2020, 1, 1))


def test_replay_context_from_wmm_and_from_numbers():
    import numpy as np

    from gyrogate.commands.replay import replay_context
    from gyrogate.errors import UsageError
    from gyrogate.records import GpsSeries

    t0 = unix(2013, 5, 1)
    gps = GpsSeries(
        np.array([t0, t0 + 1]),
        np.array([np.nan, 42.6977]),
        np.array([np.nan, 23.3219]),
        np.zeros(2),
        np.zeros(2),
        np.array([False, True]),
    )
    ctx = replay_context("wmm", gps)
    assert ctx.declination_deg == pytest.approx(4.37, abs=0.05)
    assert ctx.mag_dip_deg == pytest.approx(59.8, abs=0.5)
    assert replay_context("4.5", gps).declination_deg == 4.5
    assert replay_context(None, gps).declination_deg is None
    with pytest.raises(UsageError, match="a number of degrees or wmm"):
        replay_context("east", gps)
    sim_time = GpsSeries(
        np.array([1.0]),
        np.array([42.7]),
        np.array([23.3]),
        np.zeros(1),
        np.zeros(1),
        np.array([True]),
    )
    with pytest.raises(UsageError, match="UTC Unix seconds"):
        replay_context("wmm", sim_time)
    with pytest.raises(UsageError, match="needs a valid GPS fix"):
        replay_context("wmm", GpsSeries.empty())
