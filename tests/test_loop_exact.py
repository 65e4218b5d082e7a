"""The scheduler's figures to the microsecond, on a fake clock: lateness, jitter, overruns and
skipped slots, with the boundary cases (work ending exactly on the next deadline)."""

from __future__ import annotations

import pytest

from sarcd.daemon.loop import Deadlines
from tests.test_loop import FakeClock

T = 0.004


def sched(t0: float = 100.0) -> tuple[FakeClock, Deadlines]:
    c = FakeClock()
    c.t = t0
    d = Deadlines(T, c, c.sleep)
    d.start(t0)
    return c, d


def test_start_takes_the_given_origin() -> None:
    c, d = sched(100.0)
    c.t = 250.0
    d.start(100.0)
    assert d.due() == 100.0 and d.due(3) == pytest.approx(100.0 + 3 * T)
    d.start()  # no origin: now
    assert d.due() == 250.0


class LateClock(FakeClock):
    """A sleep that oversleeps by the given amounts, one per call, as a busy kernel does."""

    def __init__(self, late: list[float]) -> None:
        super().__init__()
        self.late = late

    def sleep(self, dt: float) -> None:
        self.t += dt + self.late.pop(0)


def test_lateness_and_jitter_are_measured_from_the_deadlines() -> None:
    c = LateClock([300e-6, 0.0, 1200e-6, 50e-6])
    c.t = 100.0
    d = Deadlines(T, c, c.sleep)
    d.start()
    for _ in range(5):
        d.wait()
        c.t += 1e-3  # the cycle's work
        assert d.finish() is False
    # Lateness 0, 300, 0, 1200, 50 us; start-to-start jitter |300|, |-300|, |1200|, |-1150|.
    assert d.lateness.count == 5 and d.lateness.max == pytest.approx(1200.0, abs=1e-6)
    assert d.lateness.percentile(50) in (49.0, 50.0)
    assert d.jitter.count == 4 and d.jitter.max == pytest.approx(1200.0, abs=1e-6)
    assert d.jitter.percentile(50) in (299.0, 300.0)


def test_the_interval_across_a_skip_is_not_jitter() -> None:
    c = FakeClock()
    d = Deadlines(T, c, c.sleep)
    d.start(0.0)
    d.wait()
    c.t += 1e-3
    d.finish()
    d.wait()
    c.t = d.due(5) + 1e-4  # overrun
    assert d.finish() is True
    d.wait()
    assert d.jitter.count == 1  # only the interval before the stall


def test_overruns_count_each_time_and_skipped_slots_add_up() -> None:
    c, d = sched()
    d.wait()
    c.t = d.due(3) + 1e-4  # a stall past three more deadlines
    assert d.finish() is True
    assert (d.overruns, d.skipped, d.k) == (1, 3, 4)  # slots 1, 2, 3 skipped
    d.wait()
    c.t = d.due(6) + 1e-4
    assert d.finish() is True
    assert (d.overruns, d.skipped, d.k) == (2, 5, 7)  # and 5, 6
    assert d.due() == pytest.approx(100.0 + 7 * T)


def test_ending_exactly_on_the_next_deadline_is_not_an_overrun() -> None:
    c, d = sched(0.0)
    d.wait()
    c.t = d.due(1)
    assert d.finish() is False and d.overruns == 0 and d.k == 1
