import re

from gyrogate.cli import main


def test_demo_reads_both_emulated_devices(capsys):
    assert main(["--log-level", "warning", "demo", "--devices-only", "--seconds", "2"]) == 0
    out = capsys.readouterr().out
    assert "PROD_ID 0x4015, self-test passed" in out
    assert "CFG-RATE 5 Hz acknowledged" in out
    polls = int(re.search(r"IMU: (\d+) polls", out).group(1))
    assert polls > 100  # 2 s at 240 Hz is 480; a loaded machine still gets well past 100
    accel = [float(v) for v in re.search(r"accel g\s+(\S+)\s+(\S+)\s+(\S+)", out).groups()]
    assert -1.3 < accel[2] < -0.7  # gravity, whatever the car is doing
    valid = int(re.search(r"GPS: \d+ fixes \((\d+) valid\)", out).group(1))
    assert valid >= 3


def test_demo_rejects_a_bad_rate(capsys):
    assert main(["demo", "--devices-only", "--rate-hz", "1000"]) == 2
    assert "outside 1..819.2 Hz" in capsys.readouterr().err
