import dataclasses

import pytest

from gyrogate.errors import UsageError
from gyrogate.settings import ConfigError
from gyrogate.sim.scenario import Scenario, load_scenario, scenario_names


def test_shipped_scenarios_load():
    names = scenario_names()
    for name in ("paper10", "city30", "long60", "clean10"):
        assert name in names
        sc = load_scenario(name)
        assert sc.name == name
    assert load_scenario("paper10").duration_s == 600.0
    assert load_scenario("city30").duration_s == 1800.0
    assert load_scenario("long60").duration_s == 3600.0


def test_paper10_is_the_papers_experiment():
    sc = load_scenario("paper10")
    assert sc.route.laps == 3 and sc.standstill_s == 5.0
    assert sc.place.lat_deg == pytest.approx(42.6977) and sc.place.lon_deg == pytest.approx(23.3219)
    # Sofia: declination +4 deg 20' (the field vector's, to within a couple of arc minutes)
    assert sc.declination_deg == pytest.approx(4 + 20 / 60, abs=0.05)


def test_long60_has_the_hard_parts():
    sc = load_scenario("long60")
    assert [d.duration_s for d in sc.mag.dropouts] == [300.0]
    assert [o.duration_s for o in sc.gps.outages] == [120.0]
    assert {e.kind for e in sc.mag.events} >= {"tram", "bridge", "truck"}


def test_unknown_name_is_a_usage_error_listing_the_shipped_ones():
    with pytest.raises(UsageError, match=r"unknown scenario 'nowhere'.*paper10"):
        load_scenario("nowhere")


def test_missing_file_is_a_usage_error(tmp_path):
    with pytest.raises(UsageError, match="no such file"):
        load_scenario(tmp_path / "absent.toml")


def test_unknown_key_is_rejected_with_its_path(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('name = "x"\n[imu.gyro]\nbias_dps = 0.1\nnoise_dps = 3\n')
    with pytest.raises(ConfigError, match=r"imu\.gyro\.noise_dps: unknown key"):
        load_scenario(f)


def test_bad_value_in_a_route_segment_names_the_index(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('[route]\nsegments = [{ kind = "straight" }, { kind = "jump" }]\n')
    with pytest.raises(ConfigError, match=r"route\.segments\[1\]\.kind"):
        load_scenario(f)


def test_a_local_directory_does_not_shadow_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper10").mkdir()
    assert load_scenario("paper10").name == "paper10"


def test_seed_override_and_clean():
    sc = load_scenario("paper10", seed=7)
    assert sc.seed == 7
    clean = sc.clean()
    assert clean.imu.gyro.bias_dps == 0 and clean.imu.gyro.noise_density_dps_rthz == 0
    assert clean.mag.hard_iron_gauss == 0 and clean.gps.outages == []
    assert dataclasses.replace(clean, name=sc.name) != sc
    assert isinstance(Scenario(), Scenario)


def test_clean10_is_paper10s_drive_with_perfect_sensors():
    clean, paper = load_scenario("clean10"), load_scenario("paper10")
    assert clean.route == paper.route and clean.seed == paper.seed
    assert clean == dataclasses.replace(
        paper.clean(), name="clean10", description=clean.description
    )
