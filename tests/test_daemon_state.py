"""A saved estimator state the daemon must not restore (NaN, a wrong-length array, a value
that overflows the filter, not JSON): the daemon as a real process starts fresh, sets the
file aside, says so in status, and saves a sound state again."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _daemon_proc import log_text, start_daemon, stop, wait_status

from gyrogate.daemon.service import STATE_NAME


@pytest.fixture(scope="module")
def saved_state(tmp_path_factory) -> dict:
    """A state file as a real run saves it."""
    data = tmp_path_factory.mktemp("first") / "data"
    proc = start_daemon(data)
    try:
        wait_status(proc, data, lambda s: s["ready"], timeout_s=60.0)
        path = data / STATE_NAME
        wait_status(proc, data, lambda s: path.exists(), timeout_s=60.0)
    finally:
        assert stop(proc) == 0, log_text(data)
    return json.loads(path.read_text(encoding="utf-8"))


def _corrupt(doc: dict, case: str) -> str:
    bad = json.loads(json.dumps(doc))
    if case == "nan":
        bad["state"]["tilt_x"][0] = math.nan
    elif case == "short":
        bad["state"]["heading_x"] = bad["state"]["heading_x"][:-1]
    elif case == "huge":
        bad["state"]["heading_p"][0][0] = 1e308
    else:
        return '{"version": 1, "method": "fused", "state": {'
    return json.dumps(bad)


@pytest.mark.parametrize("case", ["nan", "short", "huge", "truncated"])
def test_bad_state_file_is_set_aside_and_the_daemon_starts_fresh(
    tmp_path: Path, saved_state: dict, case: str
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    text = _corrupt(saved_state, case)
    (data / STATE_NAME).write_text(text, encoding="utf-8")
    proc = start_daemon(data)
    try:
        s = wait_status(
            proc,
            data,
            lambda s: (
                s["ready"]
                and s["estimate"].get("heading_deg") is not None
                and s["outbox"]["records_written"] >= 2
            ),
            timeout_s=60.0,
        )
        st = s["estimator_state"]
        assert st["restored"] is False and st["error"], st
        aside = Path(st["set_aside"])
        assert aside.parent == data and aside.name.startswith(f"{STATE_NAME}.bad-")
        assert aside.read_text(encoding="utf-8") == text  # kept, as it was
        assert any("estimator state not restored" in e["error"] for e in s["errors"])
        # A fresh state is saved over the refused one: sound, and restored at the next start.
        wait_status(proc, data, lambda s: (data / STATE_NAME).exists(), timeout_s=60.0)
    finally:
        assert stop(proc) == 0, log_text(data)
    saved = (data / STATE_NAME).read_text(encoding="utf-8")
    assert "NaN" not in saved and "Infinity" not in saved
    assert log_text(data).count('"state.refused"') == 1
    assert "Traceback" not in log_text(data)
    proc = start_daemon(data)
    try:
        s = wait_status(proc, data, lambda s: s["ready"], timeout_s=60.0)
        assert s["estimator_state"]["restored"] is True, s["estimator_state"]
    finally:
        assert stop(proc) == 0, log_text(data)
