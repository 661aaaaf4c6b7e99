"""`gyrogate bench ingest`: its figures, and end to end on a small load (no timing asserted)."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import pytest

from gyrogate.bench.ingest import StallProbe, measure
from gyrogate.cli import main
from gyrogate.fleet.db import stamp_us

REQUIRED = (
    "vehicles",
    "workers",
    "records_per_s",
    "lost",
    "duplicates_received",
    "rows_stored_twice",
    "latency_p99_ms",
)


def _at(t_s: float) -> datetime:
    return datetime.fromtimestamp(t_s, tz=UTC)


def test_latency_is_measured_to_the_logged_commit_not_the_stamp():
    published = {("car-a", 0): 100.0, ("car-a", 1): 100.0}
    stamp_s = 100.010  # ingested_at, before the transaction
    stored = [("car-a", 0, _at(stamp_s)), ("car-a", 1, _at(stamp_s))]
    commits = {stamp_us(stamp_s): 100.250}
    out = measure(published, stored, commits, [{"records": 2, "duplicates": 0}])
    assert out["latency_p99_ms"] == pytest.approx(250.0)
    assert out["latency_unmatched"] == 0 and out["rows_stored_twice"] == 0
    # the split: 10 ms before the transaction (broker, queue, batch), 240 ms in it
    assert out["before_transaction_p99_ms"] == pytest.approx(10.0)
    assert out["transaction_p99_ms"] == pytest.approx(240.0)


def test_rows_without_a_logged_commit_are_counted_not_guessed():
    published = {("car-a", 0): 100.0}
    out = measure(published, [("car-a", 0, _at(100.01))], {}, [{"records": 1}])
    assert out["latency_unmatched"] == 1 and out["latency_p99_ms"] is None


def test_rows_stored_twice_fails_when_inserts_store_a_key_twice():
    # One record, two rows: what a key including another column (t) lets through.
    published = {("car-a", 7): 100.0}
    twice = [("car-a", 7, _at(100.01)), ("car-a", 7, _at(100.02))]
    commits = {stamp_us(100.01): 100.1, stamp_us(100.02): 100.2}
    assert measure(published, twice, commits, [{"records": 2}])["rows_stored_twice"] == 1
    # The table holds one row, but the inserts reported two: stored twice and overwritten.
    once = twice[:1]
    assert measure(published, once, commits, [{"records": 2}])["rows_stored_twice"] == 1
    # Two copies received, one stored: at-least-once, absorbed.
    ok = measure(published, once, commits, [{"records": 1, "duplicates": 1}])
    assert ok["rows_stored_twice"] == 0 and ok["duplicates_received"] == 1


def test_the_stall_probe_counts_one_stall_once_from_the_next_deadline():
    """On a clock of its own: the 5 ms sleeps are on time but one, which overruns by
    120 ms; that is one late wake-up of 120 ms, and the next deadline follows it."""
    now = [0.0]
    wakeups = []

    def sleep(s: float) -> None:
        now[0] += s + (0.120 if len(wakeups) == 3 else 0.0)
        wakeups.append(now[0])
        if len(wakeups) == 10:
            probe._stop.set()

    probe = StallProbe(period_s=0.005, clock=lambda: now[0], sleep=sleep)
    probe._run()
    out = probe.result()
    assert out["host_stalls_over_100ms"] == 1 and out["host_stalls_over_10ms"] == 1
    assert out["host_lateness_max_ms"] == pytest.approx(120.0)
    assert sorted(probe.lateness_s)[:-1] == pytest.approx([0.0] * 9)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/usr/sbin/mosquitto").exists(), reason="no /usr/sbin/mosquitto")
def test_bench_ingest_small_run_on_sqlite(capsys):
    args = ["--vehicles", "40", "--seconds", "3", "--workers", "1", "--batch", "2",
            "--worker-setting", "batch_max_records=7"]  # fmt: skip
    code = main(["bench", "ingest", "--json", *args, "--publishers", "1", "--db", "sqlite"])
    assert code == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in REQUIRED:
        assert key in report
    assert report["vehicles"] == 40 and report["workers"] == 1
    assert report["worker_settings"] == {"batch_max_records": "7"}
    # Vehicle i publishes 2 records at 2*i/40 s and every 2 s after, while before 3 s.
    expected = sum(4 if 2 * i / 40 + 2 < 3 else 2 for i in range(40))
    assert report["records"] == expected
    assert report["lost"] == 0 and report["unexpected"] == 0
    assert report["rows_stored_twice"] == 0 and report["workers_reported"] == 1
    assert report["inserted_reported"] == report["stored"] == report["records"]
    assert report["latency_unmatched"] == 0 and report["latency_p99_ms"] > 0
    # the machine's own lateness in the same window, to read the latency tail beside
    assert report["host_lateness_p99_ms"] >= 0 and report["host_stalls_over_10ms"] >= 0
