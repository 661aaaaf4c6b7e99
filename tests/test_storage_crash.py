"""kill -9 against a real writer process: what was committed stays, intact; seq goes on.

The child appends blocks in a loop and prints each seq after append_block returned (after the
commit). The parent kills it with SIGKILL at a random moment, then checks the file as the
next daemon start would find it.
"""

import inspect
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gyrogate.storage import BlockStore


def block_for(seq):
    import numpy as np

    rng = np.random.default_rng(seq)
    words = rng.integers(0, 1 << 16, size=(40, 12), dtype=np.uint16)
    return words, 1.765e9 + (seq * 40 + np.arange(40)) / 240.0


CHILD = f"""
import sys
from gyrogate.storage import BlockStore
{inspect.getsource(block_for)}
store = BlockStore.open(sys.argv[1], max_page_count=int(sys.argv[2]) or None)
print("ready", store.next_block_seq, flush=True)
while True:
    seq = store.append_block(*block_for(store.next_block_seq))
    print(seq, flush=True)
"""


def _run_and_kill(db, log, rng, page_budget: int) -> tuple[int, list[int]]:
    """Start a writer, let it commit a random number of blocks, SIGKILL it mid-stream."""
    with open(log, "ab") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(db), str(page_budget)],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
        )
    try:
        ready = proc.stdout.readline().split()
        assert ready and ready[0] == "ready", f"writer did not start, see {log}"
        printed = [int(proc.stdout.readline()) for _ in range(int(rng.integers(1, 40)))]
        time.sleep(float(rng.uniform(0.0, 0.01)))  # land anywhere inside the next commit
        os.kill(proc.pid, signal.SIGKILL)
        rest = proc.stdout.read()
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    printed += [int(line) for line in rest.splitlines(keepends=True) if line.endswith("\n")]
    return int(ready[1]), printed


def _kill_loop(tmp_path, kills: int, page_budget: int = 0, seed: int = 0) -> int:
    """Returns the oldest seq left at the end (1 unless the page budget forced evictions)."""
    db, log = tmp_path / "gyrogate.db", tmp_path / "writer.log"
    rng = np.random.default_rng(seed)
    committed: set[int] = set()
    expected_start = 1
    if page_budget:
        # Fill the budget first, so that the writers are killed while they evict too.
        with BlockStore.open(db, max_page_count=page_budget) as store:
            while store.stats.full_events == 0:
                store.append_block(*block_for(store.next_block_seq))
            expected_start = store.next_block_seq
    for _ in range(kills):
        start, printed = _run_and_kill(db, log, rng, page_budget)
        assert start == expected_start, "seq must continue where the last run stopped"
        assert printed == list(range(start, start + len(printed)))
        committed |= set(printed)
        with BlockStore.open(db) as store:
            assert store.integrity_check() == "ok"
            seqs = [b.seq for b in store.iter_blocks()]
            assert store.verify_blocks() == []
            lo, hi = seqs[0], seqs[-1]
            assert seqs == list(range(lo, hi + 1))  # no gap, no duplicate
            # Every printed seq is there (except what a full page budget evicted, which is
            # only ever the oldest); at most the block being written when killed is extra.
            assert {s for s in committed if s >= lo} <= set(seqs)
            assert max(printed) <= hi <= max(printed) + 1
            if page_budget == 0:
                assert lo == 1
            for b in store.iter_blocks(max(lo, hi - 3)):
                words, t = block_for(b.seq)
                assert np.array_equal(b.words, words) and b.t_s.tobytes() == t.tobytes()
            expected_start = store.next_block_seq
            assert expected_start == hi + 1
    return lo


def test_sigkill_a_few_times(tmp_path):
    assert _kill_loop(tmp_path, kills=3, seed=1) == 1


def test_sigkill_while_a_full_page_budget_forces_evictions(tmp_path):
    assert _kill_loop(tmp_path, kills=2, page_budget=60, seed=2) > 1


@pytest.mark.field
def test_sigkill_at_30_random_moments(tmp_path):
    assert _kill_loop(tmp_path, kills=30, seed=3) == 1


@pytest.mark.field
def test_sigkill_30_times_under_a_full_page_budget(tmp_path):
    assert _kill_loop(tmp_path, kills=30, page_budget=60, seed=4) > 1
