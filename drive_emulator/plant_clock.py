"""The plant kept in step with the wall clock at a bounded cost per call, for every profile."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable

from sarcd.plant.plant import Plant

log = logging.getLogger("drive-emulator")

# A real drive has no gap to catch up on; an emulator starved by its host does. Where the plant
# costs more CPU than the time it covers (the software-emulated CI guest: 1 kHz plant steps at
# ~150 us each), integrating a long gap at once outlasts the gap, and the drive never answers
# again. 0.1 s is twice the default command watchdog: a gap that long is a stall of the host.
MAX_CATCH_UP_S = 0.1


class PlantClock:
    """Runs ``plant`` up to each ``now`` under the current held since the previous call.

    At most ``max_catch_up`` seconds of plant time per call; the rest of a longer gap is
    dropped (the motor stands still across it), counted in ``counts["plant_gap_dropped"]``
    with the time in ``dropped_s``, and logged.
    """

    def __init__(self, plant: Plant, counts: Counter[str],
                 max_catch_up: float = MAX_CATCH_UP_S) -> None:
        self.plant = plant
        self.counts = counts
        self.max_catch_up = max_catch_up
        self.t: float | None = None
        self.dropped_s = 0.0
        self._period_left = 0.0  # of the controller period under way (``period``)
        self._held = 0.0  # that period's current

    def advance_to(self, now: float, current: Callable[[], float],
                   period: float | None = None) -> None:
        """``period``: a drive controller's own (ODrive's 8 kHz velocity loop): ``current``
        is then called at each of its period boundaries, and held until the next."""
        if self.t is None:
            self.t = now
            return
        dt = now - self.t
        if dt <= 0.0:
            return
        if dt > self.max_catch_up:
            self.counts["plant_gap_dropped"] += 1
            self.dropped_s += dt - self.max_catch_up
            log.warning("plant %.3f s behind the clock (the process was starved): %.3f s of "
                        "it dropped, %.3f s in all", dt, dt - self.max_catch_up, self.dropped_s)
            dt = self.max_catch_up
        if period is None:
            self._period_left = 0.0  # a controller started later starts on its first call
            self.plant.advance(dt, current())
        else:
            # On the controller's own grid: one output per period boundary crossed, held
            # between them, however the calls fall (a frame 20 us after a tick crosses none).
            while dt > 1e-12:
                if self._period_left <= 1e-12:
                    self._held = current()
                    self._period_left = period
                h = min(dt, self._period_left)
                self.plant.advance(h, self._held)
                dt -= h
                self._period_left -= h
        self.t = now
