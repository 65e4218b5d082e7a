"""Absolute-deadline scheduling and the loop's timing statistics.

Cycle k is due at t0 + k T. A cycle that ends after the next one was due is an overrun: it is
counted and the slots already missed are skipped, never run back to back to catch up (the
ros2_control policy), so a stall cannot turn into a burst of commands on the bus.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np


class Histogram:
    """Fixed 1 us bins up to ``limit_us``: percentiles in constant memory for any run length.

    The bins are a list, not a numpy array: ``add`` runs several times a cycle, each time
    after the CPU has idled, and there a numpy scalar increment costs several times a list's
    (``python bench/cold_ops.py``)."""

    def __init__(self, limit_us: int = 50_000) -> None:
        self.bins = [0] * (limit_us + 1)
        self.limit = limit_us
        self.count = 0
        self.max = 0.0

    def add(self, value_us: float) -> None:
        v = abs(value_us)
        self.bins[min(int(v), self.limit)] += 1
        self.count += 1
        if v > self.max:
            self.max = v

    def percentile(self, p: float) -> float:
        if self.count == 0:
            return math.nan
        rank = math.ceil(p / 100.0 * self.count)
        return float(np.searchsorted(np.cumsum(self.bins), max(rank, 1)))

    def summary(self) -> dict[str, float]:
        return {"p50": self.percentile(50), "p99": self.percentile(99),
                "max": round(self.max, 1) if self.count else math.nan, "count": self.count}


class Deadlines:
    def __init__(self, period: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.period = period
        self.clock = clock
        self.sleep = sleep
        self.t0 = 0.0
        self.k = 0
        self.overruns = 0
        self.skipped = 0
        self.jitter = Histogram()  # |actual start interval - period|
        self.lateness = Histogram()  # actual start - due time
        self._last_start: float | None = None

    def start(self, t0: float | None = None) -> None:
        self.t0 = self.clock() if t0 is None else t0
        self.k = 0
        self._last_start = None

    def due(self, k: int | None = None) -> float:
        return self.t0 + (self.k if k is None else k) * self.period

    def wait(self) -> float:
        """Sleep until the current cycle is due; returns the actual start time."""
        target = self.due()
        now = self.clock()
        if now < target:
            self.sleep(target - now)
            now = self.clock()
        self.lateness.add((now - target) * 1e6)
        if self._last_start is not None:
            self.jitter.add((now - self._last_start - self.period) * 1e6)
        self._last_start = now
        return now

    def finish(self) -> bool:
        """End the current cycle: next slot, or skip past every slot already missed.

        Returns True when this cycle overran.
        """
        now = self.clock()
        nxt = self.k + 1
        if now > self.due(nxt):
            self.overruns += 1
            first_future = math.floor((now - self.t0) / self.period) + 1
            self.skipped += first_future - nxt
            nxt = first_future
            self._last_start = None  # the interval across a skip is not jitter
            self.k = nxt
            return True
        self.k = nxt
        return False


class RateLimitedLog:
    """At most one line per kind per interval, with the count of what was held back."""

    def __init__(self, interval: float, clock: Callable[[], float], log: logging.Logger) -> None:
        self.interval, self.clock, self.log = interval, clock, log
        self.last: dict[str, float] = {}
        self.held: Counter[str] = Counter()

    def warn(self, kind: str, msg: str, *args: Any) -> None:
        now = self.clock()
        if now - self.last.get(kind, -math.inf) >= self.interval:
            extra = f" ({self.held[kind]} more since last report)" if self.held[kind] else ""
            self.log.warning(msg + extra, *args)
            self.last[kind] = now
            self.held[kind] = 0
        else:
            self.held[kind] += 1
