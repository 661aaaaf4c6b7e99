"""NominalRate: the configured-rate stream kept of fast polls, on the grid of the polls
before the switch, in whole blocks, every kept poll a burst bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from gyrogate.daemon.acquisition import RawBlock
from gyrogate.daemon.nominal_rate import NominalRate


def _block(index: int, t_mono: np.ndarray, rate_hz: float) -> RawBlock:
    n = len(t_mono)
    words = (np.arange(n * 12, dtype=np.int64).reshape(n, 12) + int(t_mono[0] * 1e6)) & 0xFFFF
    return RawBlock(index, words.astype(np.uint16), t_mono, t_mono + 1.7e9, 0, rate_hz)


def _polls(t0: float, rate_hz: float, n: int) -> np.ndarray:
    return t0 + np.arange(n) / rate_hz


def test_blocks_at_the_configured_rate_pass_through_unchanged():
    nr = NominalRate(240.0)
    b = _block(0, _polls(10.0, 240.0, 40), 240.0)
    assert nr.blocks(b) == [b] and nr.flush() == []


def test_fast_polls_become_configured_rate_blocks_on_the_old_grid():
    """40 polls at 240 Hz, 11 more cut short by the switch, 5 s at 819.2 Hz, 40 at 240 Hz
    again: one poll per 1/240 s period, the first in each, every kept poll bit for bit;
    whole blocks throughout, the short ones merged with their neighbours."""
    nr = NominalRate(240.0)
    slow = _polls(10.0, 240.0, 51)
    first = _block(0, slow[:40], 240.0)
    out = nr.blocks(first)
    assert out == [first]
    assert nr.blocks(_block(1, slow[40:], 240.0)) == []  # the block the switch cut short
    fast_t = _polls(float(slow[-1]) + 1 / 819.2, 819.2, 4096)
    fast = [_block(2 + i, fast_t[i * 40 : (i + 1) * 40], 819.2) for i in range(4096 // 40 + 1)]
    fast = [b for b in fast if len(b.t_mono_s)]
    for b in fast:
        out += nr.blocks(b)
    back = _block(999, _polls(float(fast_t[-1]) + 1 / 240.0, 240.0, 40), 240.0)
    out += nr.blocks(back)
    assert nr.flush() == []
    assert all(b.rate_hz == 240.0 for b in out)
    sizes = [len(b.words) for b in out]
    assert sizes[:-1] == [40] * (len(out) - 1) and 40 <= sizes[-1] < 80
    assert out[-1].t_mono_s[-40:].tolist() == back.t_mono_s.tolist()
    t = np.concatenate([b.t_mono_s for b in out])
    assert np.array_equal(t[:51], slow)
    kept = t[51:-40]
    # one poll per 1/240 s period after the last slow poll, the first in each period
    periods = np.floor((kept - slow[-1]) * 240.0 + 1e-6)
    assert np.array_equal(periods, np.arange(1, len(kept) + 1))
    assert len(kept) == int((fast_t[-1] - slow[-1]) * 240.0)
    gaps = np.diff(kept)
    assert gaps.mean() == pytest.approx(1 / 240.0, rel=0.01)
    assert gaps.max() < 1 / 240.0 + 1 / 819.2 + 1e-9
    # bit for bit: each kept poll's words are the fast poll's at that time
    all_fast_w = np.concatenate([b.words for b in fast])
    idx = np.searchsorted(fast_t, kept)
    words = np.concatenate([b.words for b in out])
    assert np.array_equal(words[51:-40], all_fast_w[idx])
    assert np.array_equal(np.concatenate([b.t_unix_s for b in out]), t + 1.7e9)
    assert nr.fast_blocks == len(fast) and nr.fast_polls_left_out == 4096 - len(kept)


def test_the_stop_flushes_what_is_kept():
    nr = NominalRate(240.0)
    nr.blocks(_block(0, _polls(10.0, 240.0, 40), 240.0))
    assert nr.blocks(_block(1, _polls(10.2, 819.2, 40), 819.2)) == []
    (rest,) = nr.flush()
    assert 0 < len(rest.words) < 40 and rest.rate_hz == 240.0
    assert nr.flush() == []


def test_fast_polls_before_any_configured_rate_poll_start_the_grid():
    nr = NominalRate(100.0)
    nr.blocks(_block(0, _polls(5.0, 800.0, 80), 800.0))
    (rest,) = nr.flush()
    assert rest.t_mono_s[0] == 5.0 and np.diff(rest.t_mono_s) == pytest.approx(0.01)
