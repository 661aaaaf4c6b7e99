"""`gyrogate bench ingest` end to end on a small load (no timing asserted)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gyrogate.cli import main

REQUIRED = ("vehicles", "workers", "records_per_s", "lost", "duplicates", "latency_p99_ms")


@pytest.mark.slow
@pytest.mark.skipif(not Path("/usr/sbin/mosquitto").exists(), reason="no /usr/sbin/mosquitto")
def test_bench_ingest_small_run_on_sqlite(capsys):
    args = ["--vehicles", "40", "--seconds", "3", "--workers", "1", "--batch", "2"]
    code = main(["bench", "ingest", "--json", *args, "--publishers", "1", "--db", "sqlite"])
    assert code == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in REQUIRED:
        assert key in report
    assert report["vehicles"] == 40 and report["workers"] == 1
    # Vehicle i publishes 2 records at 2*i/40 s and every 2 s after, while before 3 s.
    expected = sum(4 if 2 * i / 40 + 2 < 3 else 2 for i in range(40))
    assert report["records"] == expected
    assert report["lost"] == 0 and report["duplicates"] == 0 and report["unexpected"] == 0
    assert report["stored"] == report["records"]
    assert report["latency_p99_ms"] > 0
