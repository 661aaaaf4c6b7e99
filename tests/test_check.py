"""`gyrogate check` against the emulators: all OK, and each injected fault fails its row."""

from __future__ import annotations

import pytest

from gyrogate.app.check import CheckOptions, Row, exit_code, run_checks, sim_devices
from gyrogate.cli import main
from gyrogate.commands.check import format_table

FAST = CheckOptions(gps_timeout_s=2.5, baud_probe_s=1.2, registration_timeout_s=2.0)


def _rows(*faults: str, options: CheckOptions = FAST) -> dict[tuple[str, str], Row]:
    with sim_devices(list(faults)) as (settings, openers):
        rows = run_checks(*openers, settings, options)
    return {(r.group, r.check): r for r in rows}


def test_check_sim_exits_0_with_every_row_ok(capsys):
    assert main(["check", "--sim"]) == 0
    out = capsys.readouterr().out
    table = [line.split() for line in out.splitlines()[1:-1]]
    checks = {(cells[0], cells[1]): cells[2] for cells in table}
    assert set(checks) == {
        ("spi", "PROD_ID"),
        ("spi", "self-test"),
        ("spi", "supply"),
        ("spi", "temp"),
        ("gps", "NMEA"),
        ("gps", "baud"),
        ("gps", "fix"),
        ("modem", "AT"),
        ("modem", "SIM"),
        ("modem", "network"),
        ("modem", "signal"),
        ("modem", "PDP"),
    }
    assert set(checks.values()) == {"OK"}, out
    assert out.splitlines()[-1] == "12 checks: 12 OK, 0 WARN, 0 FAIL"
    # The values are the emulators' physics: 5 V supply, 25 C, parked in Sofia, 9600 baud.
    assert "0x4015" in out and "5.000 V" in out and "25.0 C" in out
    assert "42.69770, 23.32190" in out and "IP " in out


def test_unplugged_sensor_silent_gps_and_missing_sim_fail_their_rows():
    rows = _rows("spi-unplugged", "gps-silent", "modem-no-sim")
    prod = rows["spi", "PROD_ID"]
    assert prod.status == "FAIL" and prod.value == "0xFFFF"
    assert "all ones" in prod.hint and "spi_bus" in prod.hint
    assert rows["spi", "self-test"].status == "FAIL"
    nmea = rows["gps", "NMEA"]
    assert nmea.status == "FAIL" and nmea.value.startswith("silent")
    assert "[gps] port" in nmea.hint
    assert rows["gps", "fix"].status == "FAIL"
    assert rows["modem", "AT"].status == "OK"
    sim = rows["modem", "SIM"]
    assert sim.status == "FAIL" and "SIM not inserted" in sim.value and "SIM card" in sim.hint
    assert rows["modem", "PDP"].status == "FAIL"
    assert exit_code(list(rows.values())) == 1


def test_faults_that_only_concern_one_row():
    rows = _rows("spi-low-supply", "gps-no-fix", "modem-no-network")
    assert rows["spi", "PROD_ID"].status == "OK" and rows["spi", "self-test"].status == "OK"
    supply = rows["spi", "supply"]
    assert supply.status == "FAIL" and supply.value == "4.500 V" and "4.75..5.25" in supply.hint
    assert rows["gps", "NMEA"].status == "OK"
    assert rows["gps", "fix"].status == "WARN" and "open sky" in rows["gps", "fix"].hint
    assert rows["modem", "SIM"].status == "OK"
    network = rows["modem", "network"]
    assert network.status == "FAIL" and network.value == "searching"


@pytest.mark.slow
def test_wrong_baud_is_found_and_named():
    rows = _rows("gps-wrong-baud", "spi-self-test", "modem-silent")
    baud = rows["gps", "baud"]
    assert baud.status == "FAIL" and baud.value == "NMEA at 38400, configured 9600"
    assert "baud = 38400" in baud.hint
    assert "no sentence" in rows["gps", "NMEA"].value
    assert rows["spi", "self-test"].status == "FAIL" and "X gyro" in rows["spi", "self-test"].value
    assert (
        rows["modem", "AT"].status == "FAIL" and "[uplink.modem] baud" in rows["modem", "AT"].hint
    )


def test_a_device_that_cannot_be_opened_is_one_fail_row(tmp_path):
    def missing():
        raise FileNotFoundError(2, "No such file or directory", "/dev/spidev0.0")

    with sim_devices([]) as (settings, (_, gps, modem)):
        rows = run_checks(missing, gps, modem, settings, FAST)
    spi = [r for r in rows if r.group == "spi"]
    assert len(spi) == 1 and spi[0].status == "FAIL" and "/dev/spidev0.0" in spi[0].hint


def test_table_and_exit_code():
    rows = [Row("gps", "fix", "WARN", "no fix in 3 epochs", "rerun"), Row("spi", "temp", "OK", "1")]
    assert exit_code(rows) == 0  # WARN is not a failure
    text = format_table(rows)
    assert text.splitlines()[0].split() == [
        "device",
        "check",
        "status",
        "value",
        "what",
        "to",
        "do",
    ]
    assert exit_code([*rows, Row("spi", "supply", "FAIL", "4.5 V")]) == 1


def test_sim_fault_without_sim_is_a_usage_error(capsys):
    assert main(["check", "--sim-fault", "gps-silent"]) == 2
