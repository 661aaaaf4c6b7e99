import math

import numpy as np
import pytest

from gyrogate.settings import load_settings
from gyrogate.sim.drive import generate_drive
from gyrogate.sim.scenario import Scenario
from gyrogate.sim.source import SOFIA_FIELD_NED_GAUSS
from gyrogate.sim.world import World

SOFIA_NORM = math.sqrt(sum(c * c for c in SOFIA_FIELD_NED_GAUSS))
SOFIA_DIP_DEG = math.degrees(
    math.atan2(SOFIA_FIELD_NED_GAUSS[2], math.hypot(*SOFIA_FIELD_NED_GAUSS[:2]))
)


@pytest.fixture(scope="module")
def clean():
    return World.from_scenario("clean10")


def test_clean_field_has_sofias_magnitude_and_dip_at_every_attitude(clean):
    t = np.arange(0, 600, 0.5)
    m = clean.sensors.at(t, ["mag_x", "mag_y", "mag_z"])
    assert np.linalg.norm(m, axis=1) == pytest.approx(np.full(len(t), SOFIA_NORM), rel=1e-9)
    # the Earth's down axis seen in the body: third row of the body-to-NED matrix
    i = np.round(t * clean.trajectory.rate_hz).astype(int)
    down_body = clean.trajectory.dcm[i, 2, :]
    dip = np.degrees(np.arcsin(np.sum(m * down_body, axis=1) / SOFIA_NORM))
    assert dip == pytest.approx(np.full(len(t), SOFIA_DIP_DEG), abs=1e-6)
    assert pytest.approx(59.5, abs=0.2) == SOFIA_DIP_DEG


def test_the_compass_heading_of_a_clean_level_car_is_true_heading_minus_declination(clean):
    t = np.array([2.0])  # at rest, level, pointing north
    mx, my, _ = clean.sensors.at(t, ["mag_x", "mag_y", "mag_z"])[0]
    magnetic = math.degrees(math.atan2(-my, mx))
    assert magnetic + clean.declination_deg == pytest.approx(0.0, abs=1e-9)
    assert clean.declination_deg == pytest.approx(4 + 20 / 60, abs=0.05)


def test_car_iron_distorts_the_field():
    w = World.from_scenario("paper10")
    m = w.sensors.at(np.arange(0, 600, 1.0), ["mag_x", "mag_y", "mag_z"])
    norm = np.linalg.norm(m, axis=1)
    assert norm.std() > 0.005  # hard/soft iron: the norm changes with heading
    assert np.abs(w.mag_model.hard_iron_gauss).max() <= 0.05
    s = w.mag_model.soft_iron
    assert s == pytest.approx(s.T)


@pytest.fixture(scope="module")
def long60():
    return World.from_scenario("long60")


def test_disturbance_events_add_field_only_while_they_last(long60):
    events = long60.mag_model.events
    kinds = {e.kind for e in events}
    assert {"tram", "bridge", "truck"} <= kinds
    assert len(events) > 20  # the listed ones and ~30 per hour at seeded times
    tram = next(e for e in events if e.kind == "tram" and e.t_s == 420.0)
    d = long60.mag_model.disturbance_ned(
        np.array([tram.t_s - 1, tram.t_s + tram.duration_s / 2, tram.t_s + tram.duration_s + 1])
    )
    norms = np.linalg.norm(d, axis=1)
    assert norms[1] >= tram.amplitude_gauss * 0.99
    quiet = [
        t
        for t in (tram.t_s - 1, tram.t_s + tram.duration_s + 1)
        if not any(e.t_s <= t < e.t_s + e.duration_s for e in events)
    ]
    assert np.linalg.norm(long60.mag_model.disturbance_ned(np.array(quiet)), axis=1).max() == 0


def test_dropout_gives_none_from_the_source_and_nan_rows_in_a_drive(long60):
    src = long60.imu_source()
    readings = [src.sample(t) for t in (1799.9, 1800.0, 1950.0, 2099.99, 2100.0)]
    assert [r.mag_gauss is None for r in readings] == [False, True, True, True, False]
    table = {
        "duration_s": 20.0,
        "mag": {"dropouts": [{"t_s": 10.0, "duration_s": 5.0}]},
    }
    drive = generate_drive(World(load_settings(Scenario, table)), 240.0)
    lost = np.isnan(drive.imu.mag_gauss).all(axis=1)
    assert np.array_equal(lost, (drive.imu.t_s >= 10.0) & (drive.imu.t_s < 15.0))
    assert not np.isnan(drive.imu.mag_gauss[~lost]).any()
    assert np.array_equal(drive.truth["mag_lost"] == 1, lost)
