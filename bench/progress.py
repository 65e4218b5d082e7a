"""Progress of a long benchmark on the terminal: elapsed, remaining, the current figure.

One line on stderr, rewritten in place at most once a second, and only when stderr is a
terminal: in CI logs and pipes the benchmarks print their results and nothing else.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO


class Progress:
    def __init__(self, label: str, stream: TextIO | None = None,
                 clock: Callable[[], float] = time.monotonic, every_s: float = 1.0) -> None:
        self.label, self.clock, self.every_s = label, clock, every_s
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty()
        self.start = clock()
        self._last = -float("inf")

    def update(self, fraction: float, figure: str = "") -> None:
        """``fraction`` of the work done (0..1); ``figure`` what it measures so far."""
        now = self.clock()
        if not self.enabled or now - self._last < self.every_s:
            return
        self._last = now
        elapsed = now - self.start
        left = f"{elapsed * (1 - fraction) / fraction:.0f} s left" if fraction > 0 else "-"
        self.stream.write(f"\r\x1b[K{self.label}: {100 * fraction:.0f} %, {elapsed:.0f} s "
                          f"elapsed, {left}{', ' + figure if figure else ''}")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
