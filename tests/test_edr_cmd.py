"""`gyrogate edr list|export`: a recorder file with two windows, one acknowledged."""

from __future__ import annotations

import csv
import json

import pytest

from gyrogate.bench.edr import resting_blocks
from gyrogate.cli import main
from gyrogate.csvio import IMU_COLUMNS
from gyrogate.storage.edr import EdrRecorder, EdrSettings, EdrStore, edr_path
from gyrogate.storage.edr_upload import SUMMARY_PART, EdrUploadQueue


@pytest.fixture
def db(tmp_path):
    db = tmp_path / "gyrogate.db"
    store = EdrStore.open(edr_path(db))
    rec = EdrRecorder(store, EdrSettings(pre_s=1.0, post_s=0.5), 300, ["+x", "+y", "+z"],
                      lambda fn, *a: fn(*a))  # fmt: skip
    blocks = resting_blocks(24)
    for n, b in enumerate(blocks):
        trigger = (float(b.t_unix_s[0]), 6.5) if n in (8, 18) else None
        rec.add_block(b.words, b.t_unix_s, trigger)
    store.acknowledge(1)
    upload = EdrUploadQueue.open(store, blocks_per_chunk=4)
    edr_id, part, _ = upload.next_message("car-001")  # window 2: its summary, one chunk
    assert (edr_id, part) == (2, SUMMARY_PART)
    upload.accepted(2, SUMMARY_PART)
    upload.accepted(2, 0)
    upload.close()
    store.close()
    return db


def test_list_shows_each_window(db, capsys):
    assert main(["edr", "list", "--db", str(db)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("2 windows in")
    assert "acknowledged" in out[1]
    first, second = out[2].split(), out[3].split()
    assert first[0] == "1" and first[2] == "impact" and first[3] == "6.50" and first[-1] == "yes"
    assert second[0] == "2" and second[-4] == "complete" and second[-1] == "no"
    # the upload: summary and one of the window's chunks (11 blocks, 4 a chunk) accepted,
    # no block found corrupt; none for a window whose upload never began
    assert first[-3] == "-" and second[-3] == "1/3"
    assert first[-2] == "-" and second[-2] == "0"


def test_export_writes_csv_summary_and_plot(db, tmp_path, capsys):
    out = tmp_path / "out"
    # the EDR file itself works as --db too
    assert main(["edr", "export", "2", "--out", str(out), "--db", f"{db}.edr.sqlite"]) == 0
    with open(out / "imu.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == IMU_COLUMNS  # the columns `gyrogate export` writes
    assert len(rows) - 1 == 240 + 40 + 120  # 1 s before, the trigger block, 0.5 s after
    summary = json.loads((out / "summary.json").read_text())
    assert summary["format"] == "gyrogate-edr-summary" and summary["v"] == 1
    assert summary["edr_id"] == 2 and summary["state"] == "complete"
    assert summary["max_delta_v"]["resultant_mps"] < 0.05  # a car at rest
    assert (out / "delta_v.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "wrote imu.csv, summary.json, delta_v.png" in capsys.readouterr().out


def test_unknown_window_and_missing_file_are_usage_errors(db, tmp_path, capsys):
    assert main(["edr", "export", "9", "--db", str(db), "--out", str(tmp_path / "o")]) == 2
    assert "no window 9" in capsys.readouterr().err
    assert main(["edr", "list", "--db", str(tmp_path / "none.db")]) == 2
    assert "no event data recorder file" in capsys.readouterr().err


def test_bench_edr_reports_one_json_object(tmp_path, capsys):
    assert main(["bench", "edr", "--blocks", "60", "--windows", "1", "--dir", str(tmp_path),
                 "--json"]) == 0  # fmt: skip
    report = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert report["bench"] == "edr" and report["pre_blocks"] == 31
    assert set(report["block_us"]) == {"median", "p99", "max"}
    assert report["post_blocks"] == 29 and report["window_bytes"] == (31 + 29) * 40 * 32
    assert main(["bench", "edr", "--blocks", "10"]) == 2
