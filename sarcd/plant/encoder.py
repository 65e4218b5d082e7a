"""What a drive measures: quantised encoder counts and a tracking-loop velocity estimate."""

from __future__ import annotations

import math
from dataclasses import dataclass

from sarcd.schema import option


@dataclass(frozen=True)
class EncoderParams:
    counts_per_rev: int = option(16384, unit="counts/rev", ge=4, le=2**24,
                                 doc="encoder resolution (after quadrature)")
    velocity_bandwidth: float = option(
        200.0, unit="rad/s", gt=0.0, le=20000.0,
        doc="bandwidth of the drive's velocity tracking loop (PLL), run at the plant rate")

    @property
    def rad_per_count(self) -> float:
        return 2.0 * math.pi / self.counts_per_rev


def counts(params: EncoderParams, q: float) -> int:
    """Encoder reading of position q (rad): the count whose interval contains q."""
    return math.floor(q / params.rad_per_count)


INT32_SPAN = 2**32


def wrap_int32(count: int) -> int:
    """What a drive's INT32 position register holds for ``count``: it rolls over from
    2^31 - 1 to -2^31, as a 32-bit counter does (at 2^24 counts/rev after 128 revolutions)."""
    return (count + 2**31) % INT32_SPAN - 2**31


class CountUnwrap:
    """A drive's INT32 position count, extended across its roll-over, as a motion controller
    extends a hardware counter: each reading is taken as the one nearest the last (a step of
    under 2^31 counts between two readings). The first reading is taken as it is.

    A step of more than a quarter span (2^30 counts: 64 revolutions at 2^24 counts/rev between
    two samples) is no motion but a garbage reading, such as bit 31 flipped: it is returned
    as read (the axis refuses it as implausible) and the next reading is extended from the
    last one before it. Taken as the new reference, a half-span glitch would shift every later
    reading by a whole span, and the axis would trip on readings that are right."""

    __slots__ = ("_last", "_total")
    GARBAGE = 2**30

    def __init__(self) -> None:
        self._last: int | None = None
        self._total = 0

    def __call__(self, raw: int) -> int:
        last = self._last
        if last is None:
            self._last, self._total = raw, raw
            return raw
        step = wrap_int32(raw - last)
        if abs(step) > self.GARBAGE:
            return self._total + step
        self._last = raw
        self._total += step
        return self._total


def position_from_counts(count: int, counts_per_rev: int) -> float:
    """Centre of the count's interval: the unbiased position for a floor quantiser.

    The one conversion back from counts that the daemon's links and the simulator share.
    """
    return (count + 0.5) * (2.0 * math.pi / counts_per_rev)


class VelocityTracker:
    """Type-3 tracking loop on the count stream, as resolver-to-digital converters run it.

    States: position, velocity, acceleration; all three poles at -w (k1 = 3w, k2 = 3w^2,
    k3 = w^3). A type-2 loop's velocity integrator (ODrive's PLL) lags by 2a/w under
    acceleration a, which at 600 rad/s put a 3 ms velocity lag into the controller and tripled
    its tracking error; the third state removes that lag, leaving an error of 3 jerk / w^2.
    """

    def __init__(self, params: EncoderParams, pos0: float = 0.0) -> None:
        w = params.velocity_bandwidth
        self.k1 = 3.0 * w
        self.k2 = 3.0 * w * w
        self.k3 = w * w * w
        self.pos = pos0
        self.vel = 0.0
        self.acc = 0.0
        self.res = params.rad_per_count

    def update(self, count: int, h: float) -> None:
        # Count centre: the floor quantiser is biased by half a count.
        err = (count + 0.5) * self.res - self.pos
        self.pos += h * (self.vel + self.k1 * err)
        self.vel += h * (self.acc + self.k2 * err)
        self.acc += h * self.k3 * err
