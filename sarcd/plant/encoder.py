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
