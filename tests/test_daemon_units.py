"""The daemon's pieces without processes: block health, backoff, the pipeline's pairing of
fixes with blocks, heading records, integration across a host stall, the status file."""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import pytest

from gyrogate.backoff import Backoff
from gyrogate.daemon.health import SensorHealth, check_block
from gyrogate.daemon.pipeline import Pipeline
from gyrogate.daemon.status import read_status, status_line, write_status
from gyrogate.drivers.adis16405 import registers as r
from gyrogate.drivers.adis16405.mounting import Mounting
from gyrogate.estimator.api import EstimatorContext, make_estimator
from gyrogate.records import GpsFix, GpsSeries, HeadingSeries, ImuSeries
from gyrogate.storage.recording import block_fix_windows

IDENTITY = Mounting((0, 1, 2), (1, 1, 1))
RATE_HZ = 240.0


def _word14(value: int, nd: bool = True) -> int:
    return (value & 0x3FFF) | (r.FLAG_ND if nd else 0)


def raw_block(n: int, yaw_dps: float = 0.0, nd: bool = True) -> np.ndarray:
    """n bursts of a level sensor turning at yaw_dps, the magnetometer reading a field to
    the north (0.2 G) and down (0.4 G)."""
    w = np.zeros((n, r.BURST_WORDS), dtype=np.uint16)
    w[:, 0] = 0x8000 | 1666  # supply ~5 V
    w[:, 3] = _word14(round(yaw_dps / r.GYRO_DPS_PER_LSB[300]), nd)
    w[:, 1] = _word14(0, nd)
    w[:, 2] = _word14(0, nd)
    w[:, 6] = _word14(round(-1.0 / r.ACCEL_G_PER_LSB), nd)
    w[:, 7] = _word14(round(0.2 / r.MAG_GAUSS_PER_LSB), nd)
    w[:, 9] = _word14(round(0.4 / r.MAG_GAUSS_PER_LSB), nd)
    return w


def test_check_block_counts_unreadable_alarm_and_new_data() -> None:
    w = raw_block(40)
    w[:5] = 0xFFFF
    w[5:8] = 0
    w[10, 4] |= r.FLAG_EA
    w[20:30, 1] &= ~np.uint16(r.FLAG_ND)
    c = check_block(w)
    assert (c.frames, c.unreadable, c.all_ones, c.alarm) == (40, 8, 5, 1)
    assert c.new_data == 40 - 8 - 10


def test_sensor_health_lost_once_then_recovered() -> None:
    h = SensorHealth()
    assert h.observe(check_block(raw_block(40)), 0) is None and h.state == "ok"
    dead = np.full((40, r.BURST_WORDS), 0xFFFF, dtype=np.uint16)
    assert h.observe(check_block(dead), 1) == "lost"
    assert h.observe(check_block(dead), 2) is None  # reported once per outage
    assert h.state == "lost" and h.outages == 1 and "all ones" in h.detail
    h.recovered(reconfigured=True, outage_s=1.0)
    assert h.state == "ok" and h.recoveries == 1
    assert h.observe(check_block(raw_block(40, nd=False)), 3) is None
    assert h.state == "stale"


def test_backoff_doubles_to_the_cap_with_bounded_jitter() -> None:
    b = Backoff(0.1, 2.0, jitter=0.2, rng=random.Random(1))
    delays = [b.next_delay_s() for _ in range(10)]
    bases = [min(2.0, 0.1 * 2**i) for i in range(10)]
    for d, base in zip(delays, bases, strict=True):
        assert 0.8 * base <= d <= 1.2 * base
    assert max(delays) <= 2.4
    b.reset()
    assert b.next_delay_s() <= 0.12


class _Recorder:
    """An estimator that remembers what each block got."""

    name = "recorder"

    def __init__(self) -> None:
        self.calls: list[tuple[ImuSeries, GpsSeries]] = []

    def update(self, imu: ImuSeries, gps: GpsSeries) -> HeadingSeries:
        self.calls.append((imu, gps))
        n = len(imu)
        z = np.zeros(n)
        return HeadingSeries(imu.t_s, z + 90.0, z, z, np.zeros((n, 3)), z + 1.0)

    def get_state(self) -> dict:
        return {}

    def set_state(self, state) -> None:
        pass


def _fix(t: float) -> GpsFix:
    return GpsFix(t, 42.0, 23.0, 500.0, 10.0, 45.0, True, 1.0, 8)


def _pipeline(est, **kw) -> Pipeline:
    return Pipeline(est, gyro_range_dps=300, mounting=IDENTITY, vehicle="car-x", method="raw", **kw)


def test_fixes_go_to_the_block_their_time_falls_in() -> None:
    est = _Recorder()
    p = _pipeline(est)
    t0 = 1000.0
    fixes = [_fix(t0 + k * 0.2) for k in range(1, 30)]  # 5 Hz
    times = t0 + np.arange(5 * 40) / RATE_HZ
    fi = 0
    for k in range(5):
        t = times[40 * k : 40 * (k + 1)]
        p.add_block(raw_block(40), t)
        # Fixes arrive a little after their time, as from a UART.
        while fi < len(fixes) and fixes[fi].t_unix_s <= t[-1] - 0.05:
            p.add_fix(fixes[fi])
            fi += 1
    p.advance(final=True)
    assert len(est.calls) == 5
    windows = block_fix_windows([float(c[0].t_s[0]) for c in est.calls])
    given = [c[1].t_s for c in est.calls]
    received = np.array([f.t_unix_s for f in fixes[:fi]])
    for (lo, hi), got in zip(windows, given, strict=True):
        want = received[(received >= lo) & (received < hi)]
        assert np.array_equal(got, want)
    assert p.late_fixes == 0


def test_a_block_waits_for_its_fixes_at_most_gps_hold_s() -> None:
    est = _Recorder()
    p = _pipeline(est, gps_hold_s=0.5)
    t = 2000.0 + np.arange(400) / RATE_HZ
    for k in range(10):
        p.add_block(raw_block(40), t[40 * k : 40 * (k + 1)])
    # No fix ever: a block goes through once the newest is 0.5 s of sensor time past it.
    done = len(est.calls)
    newest = t[-1]
    assert done >= 1
    last_boundary = float(est.calls[-1][0].t_s[-1])
    assert newest - last_boundary >= 0.5 - 1 / RATE_HZ
    assert p.pending_blocks() == 10 - done


def test_one_record_per_second_at_the_sample_times() -> None:
    est = _Recorder()
    p = _pipeline(est)
    t = 3000.3 + np.arange(240 * 5) / RATE_HZ
    records = []
    for k in range(0, len(t), 40):
        records += p.add_block(raw_block(40), t[k : k + 40])
        p.add_fix(_fix(float(t[k + 39])))
    records += p.advance(final=True)
    stamps = [rec.t_unix_s for rec in records]
    assert len(records) == 5  # 3001 .. 3005
    assert all(s in set(t.tolist()) for s in stamps)
    assert [math.ceil(s - 1e-9) for s in stamps] == [3001, 3002, 3003, 3004, 3005]
    assert all(0 <= s - round(s) < 1 / RATE_HZ for s in stamps)
    assert all(rec.heading_deg == 90.0 and rec.vehicle == "car-x" for rec in records)
    assert all(rec.gps_ok for rec in records[1:])


def test_unreadable_frames_never_reach_the_estimator() -> None:
    est = _Recorder()
    p = _pipeline(est)
    w = raw_block(40)
    w[10:20] = 0xFFFF
    t = 10.0 + np.arange(40) / RATE_HZ
    p.add_block(w, t)
    p.advance(final=True)
    assert len(est.calls[0][0]) == 30 and p.dropped_frames == 10
    assert not np.isin(t[10:20], est.calls[0][0].t_s).any()


@pytest.mark.parametrize("stall_s", [0.02, 0.08])
def test_heading_integrates_across_a_host_stall(stall_s: float) -> None:
    """After a stall the samples keep their true times (no sample takes the time of a later
    read), and the gyro is integrated over the real gap: a steady 12 deg/s turn gives
    12 deg/s x elapsed time, stall included."""
    yaw_dps = 12.0
    p = _pipeline(make_estimator("raw", EstimatorContext(0.0)))
    t = 50.0 + np.arange(400) / RATE_HZ
    t[200:] += stall_s  # the polls that would have fallen in the stall never happened
    out = []
    for k in range(0, 400, 40):
        p.add_block(raw_block(40, yaw_dps), t[k : k + 40])
    p.advance(final=True)
    out = p.latest
    expected = yaw_dps * (t[-1] - t[0]) % 360.0
    assert out.heading_deg == pytest.approx(expected, abs=1e-6 + yaw_dps * 0.05 / 240)
    assert out.t_s == t[-1]


def test_status_file_roundtrip_turns_nan_into_null(tmp_path: Path) -> None:
    status = {
        "acquisition": {"rate_hz": 239.9, "missed": 3},
        "outbox": {"backlog": 12},
        "estimate": {"heading_deg": float("nan")},
        "sensor": {"state": "ok"},
        "gps": {"state": "silent"},
    }
    write_status(tmp_path, status)
    back = read_status(tmp_path)
    assert back["estimate"]["heading_deg"] is None
    assert back["acquisition"] == {"rate_hz": 239.9, "missed": 3}
    line = status_line(back)
    assert "239.9 Hz" in line and "missed 3" in line and "backlog 12" in line
    assert "gps silent" in line
    assert not list(tmp_path.glob(".*tmp"))
