import pytest

from gyrogate.daemon.pacing import DeadlineTicker, LatenessStats


class FakeTime:
    """A clock whose sleeps advance it exactly, plus scripted stalls."""

    def __init__(self):
        self.t = 100.0
        self.stalls: dict[int, float] = {}
        self.sleeps = 0

    def clock(self):
        return self.t

    def sleep(self, dt):
        self.sleeps += 1
        self.t += dt + self.stalls.pop(self.sleeps, 0.0)


def test_deadlines_are_absolute_and_on_time():
    ft = FakeTime()
    ticker = DeadlineTicker(240.0, clock=ft.clock, sleep=ft.sleep)
    ticks = [ticker.wait() for _ in range(480)]
    assert ticks[-1].deadline_s == pytest.approx(100.0 + 479 / 240.0)
    assert all(t.missed == 0 and abs(t.lateness_s) < 1e-9 for t in ticks)


def test_a_stall_skips_and_counts_the_deadlines_it_covered():
    ft = FakeTime()
    ticker = DeadlineTicker(100.0, clock=ft.clock, sleep=ft.sleep)
    ft.stalls[10] = 0.0555  # a 55.5 ms host stall during the 10th sleep
    ticks = [ticker.wait() for _ in range(20)]
    stalled = ticks[10]  # tick 0 needs no sleep, so the 10th sleep is tick 10's
    assert stalled.missed == 5  # deadlines 10..14 passed during the stall
    assert stalled.index == 10 + 5
    # Late by the whole stall, measured from the deadline it woke for, not the one skipped to.
    assert stalled.lateness_s == pytest.approx(0.0555, abs=1e-9)
    assert ticker.missed_total == 5
    # After the stall the schedule is the original one, not shifted.
    assert ticks[11].deadline_s == pytest.approx(100.0 + 16 * 0.01)
    assert ticks[11].lateness_s == pytest.approx(0.0, abs=1e-9)


def test_lateness_percentiles():
    stats = LatenessStats(window=100)
    for i in range(200):
        stats.add(i * 1e-3)
    p50, p99 = stats.percentiles_ms(50, 99)
    assert stats.count == 200
    assert p50 == pytest.approx(149.5)  # only the last 100 (100..199 ms) count
    assert p99 == pytest.approx(198.01)
    assert LatenessStats().percentiles_ms(50)[0] != LatenessStats().percentiles_ms(50)[0]


def test_lateness_percentiles_of_the_last_ticks():
    import numpy as np

    # Before and after the ring wraps, the newest ticks across its end, and `last` beyond
    # what is kept (the whole window, as without it).
    for total, last in ((50, 30), (230, 40), (250, 30), (199, 99), (250, 100), (250, 500)):
        stats = LatenessStats(window=100)
        values = np.arange(total) * 1e-3
        for lo in range(0, total, 7):
            stats.add_many(values[lo : lo + 7])
        want = np.percentile(values[-min(last, 100) :], (50, 99)) * 1e3
        assert stats.percentiles_ms(50, 99, last=last) == want.tolist(), (total, last)
    assert stats.percentiles_ms(50, 99, last=100) == stats.percentiles_ms(50, 99)


def test_read_gaps_are_counted_across_blocks():
    import numpy as np

    from gyrogate.daemon.acquisition import AcquisitionStats

    st = AcquisitionStats()
    st.add_read_times(np.array([0.0, 0.004, 0.008, 0.070]))  # a 62 ms gap inside the block
    st.add_read_times(np.array([0.180, 0.184]))  # a 110 ms gap between two blocks
    assert st.longest_gap_s == pytest.approx(0.110)
    assert (st.gaps_over_10ms, st.gaps_over_50ms, st.gaps_over_100ms) == (2, 2, 1)


def test_lateness_added_per_block_equals_per_tick():
    import numpy as np

    one, many = LatenessStats(window=100), LatenessStats(window=100)
    values = np.arange(337) * 1e-4
    for v in values:
        one.add(float(v))
    for block in (values[:40], values[40:77], values[77:80], values[80:337]):  # wraps, and
        many.add_many(block)  # one block longer than the window
    assert many.count == one.count == 337
    assert many.window.tolist() == one.window.tolist()
    assert many.percentiles_ms(50, 99) == one.percentiles_ms(50, 99)


def test_sleep_to_next_leaves_the_tick_without_allocating_one():
    ft = FakeTime()
    ticker = DeadlineTicker(100.0, clock=ft.clock, sleep=ft.sleep)
    ft.stalls[3] = 0.0255
    late = [ticker.sleep_to_next() for _ in range(5)]
    assert (ticker.index, ticker.missed_total) == (6, 2)
    assert late[3] == pytest.approx(0.0255, abs=1e-9)
    assert ticker.deadline_s == pytest.approx(100.0 + 6 * 0.01)
