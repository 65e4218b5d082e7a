"""The absolute-deadline scheduler with a fake clock: overruns skip, never burst."""

from __future__ import annotations

import pytest

from sarcd.loop import Deadlines, Histogram


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


def test_cycles_start_on_absolute_deadlines() -> None:
    c = FakeClock()
    d = Deadlines(0.001, c, c.sleep)
    d.start(0.0)
    starts = []
    for _ in range(5):
        starts.append(d.wait())
        c.t += 0.0003  # work
        assert d.finish() is False
    assert starts == pytest.approx([0.0, 0.001, 0.002, 0.003, 0.004])
    assert d.overruns == 0


def test_overrun_counts_once_and_skips_missed_slots() -> None:
    c = FakeClock()
    d = Deadlines(0.001, c, c.sleep)
    d.start(0.0)
    d.wait()
    c.t += 0.0035  # a stall over three and a half periods
    assert d.finish() is True
    assert d.overruns == 1 and d.skipped == 3 and d.k == 4
    assert d.wait() == pytest.approx(0.004)  # the next due slot, not a burst of catch-up cycles


def test_histogram_percentiles() -> None:
    h = Histogram(limit_us=1000)
    for v in range(1, 101):
        h.add(float(v))
    assert h.percentile(50) == 50 and h.percentile(99) == 99 and h.max == 100
    h.add(5000.0)  # beyond the bins: counted in the top bin, max kept exactly
    assert h.max == 5000.0 and h.percentile(100) == 1000
