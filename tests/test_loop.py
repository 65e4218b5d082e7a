"""The absolute-deadline scheduler with a fake clock: overruns skip, never burst."""

from __future__ import annotations

import math

import pytest

from sarcd.daemon.loop import Deadlines, Histogram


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


def test_histogram_summary_of_none_one_and_many() -> None:
    empty = Histogram(limit_us=1000).summary()
    assert empty["count"] == 0 and all(math.isnan(empty[k]) for k in ("p50", "p99", "max"))
    one = Histogram(limit_us=1000)
    one.add(-5.26)  # a magnitude, rounded to 0.1 us for the max
    assert one.summary() == {"p50": 5.0, "p99": 5.0, "max": 5.3, "count": 1}
    assert one.percentile(1) == 5.0  # the lowest rank is the first sample, not the second
    small = Histogram(limit_us=1000)
    small.add(0.26)
    assert small.max == 0.26 and small.summary()["max"] == 0.3  # under 1 us: kept, rounded
    many = Histogram()
    for v in range(1, 201):
        many.add(float(v) + 0.04)
    assert many.summary() == {"p50": 100.0, "p99": 198.0, "max": 200.0, "count": 200}
    assert Histogram().summary()["count"] == 0 and len(Histogram().bins) == 50_001


def test_bounded_recorder_keeps_the_newest_rows_in_order() -> None:
    from sarcd.results.record import COLUMNS, Recorder

    rec = Recorder(maxlen=5)
    assert len(rec) == 0 and len(rec.columns()["t"]) == 0
    for k in range(3):
        rec.add((float(k),) * len(COLUMNS))
    assert len(rec) == 3 and list(rec.columns()["t"]) == [0.0, 1.0, 2.0]
    for k in range(3, 12):
        rec.add((float(k),) * len(COLUMNS))
    cols = rec.columns()
    assert len(rec) == 5 and list(cols["t"]) == [7.0, 8.0, 9.0, 10.0, 11.0]
    assert list(cols["omega_abs"]) == list(cols["t"])
    # Each value lands in its own column, in the row it came with, across the ring's wrap.
    for k in range(12, 19):
        rec.add(tuple(100.0 * k + j for j in range(len(COLUMNS))))
    cols = rec.columns()
    for j, c in enumerate(COLUMNS):
        assert list(cols[c]) == [100.0 * k + j for k in range(14, 19)], c
    unbounded = Recorder()
    for k in range(12):
        unbounded.add((float(k),) * len(COLUMNS))
    assert len(unbounded) == 12 and unbounded.columns()["t"][-1] == 11.0
