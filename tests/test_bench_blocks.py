"""`gyrogate bench blocks`: one JSON object with every part's CPU per block at each rate (no
figure is asserted: they are the machine's)."""

from __future__ import annotations

import json

from gyrogate.cli import main


def test_bench_blocks_reports_every_part_per_rate(capsys):
    assert main(["bench", "blocks", "--seconds", "3", "--rates", "240,819.2", "--reps", "1",
                 "--json"]) == 0  # fmt: skip
    report = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert report["bench"] == "blocks" and report["scenario"] == "paper10"
    for rate, blocks in (("240", 18), ("819.2", 62)):
        r = report[rate]
        assert r["blocks"] == blocks
        parts = {"decode", "health", "estimator", "events", "storage", "event_loop"}
        assert set(r["us_per_block"]) == parts
        assert all(v > 0 for v in r["us_per_block"].values())
    assert main(["bench", "blocks", "--reps", "0"]) == 2
