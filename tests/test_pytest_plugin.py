"""The pytest plugin as another project's CI uses it: a test file of theirs, run by pytester."""

import pytest

pytest_plugins = ["pytester"]

EXAMPLE = """
import pytest
from gyrogate.drivers.adis16405 import Adis16405, ProbeError
from gyrogate.drivers.gps import GpsReceiver
from gyrogate.sim.clock import ManualClock


def test_imu_at_rest(fake_adis16405):
    imu = Adis16405(fake_adis16405, bus_name="fake0.0")
    imu.probe()
    frame = imu.burst_read()
    assert frame.accel_g[2] == pytest.approx(-1.0, abs=0.01)


@pytest.mark.gyrogate_adis16405(clock=ManualClock(), faults=[(0.0, "unplug")])
def test_unplugged(fake_adis16405):
    with pytest.raises(ProbeError):
        Adis16405(fake_adis16405, bus_name="fake0.0").probe()


@pytest.mark.gyrogate_gps(rate_hz=2, baud=38400)
def test_gps_fix(gps_emulator, gps_serial):
    assert gps_emulator.baud == 38400
    fix = GpsReceiver(gps_serial).read_fix(timeout_s=5)
    assert fix.valid and fix.lat_deg == pytest.approx(42.6977, abs=1e-4)


def test_scenario_devices(adis16405_factory):
    dev = adis16405_factory(scenario="paper10", clock=ManualClock(3.0))
    imu = Adis16405(dev, bus_name="fake0.0")
    imu.probe()
    assert abs(imu.burst_read().accel_g[2] + 1.0) < 0.2
"""


def test_fixtures_work_from_another_projects_test_file(pytester: pytest.Pytester):
    pytester.makepyfile(test_example=EXAMPLE)
    result = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=4)


def test_markers_are_registered(pytester: pytest.Pytester):
    result = pytester.runpytest_subprocess("--markers")
    result.stdout.fnmatch_lines(["*gyrogate_adis16405*", "*gyrogate_gps*"])


def test_the_readme_example_runs(pytester: pytest.Pytester):
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("## Simulated devices for your CI", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    assert len(code.strip().splitlines()) <= 12
    pytester.makepyfile(test_readme=code)
    result = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=1)
