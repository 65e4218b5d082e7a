"""The drive's side of the loop: motor, encoder and velocity tracker at the plant's own rate."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from sarcd.plant.encoder import EncoderParams, VelocityTracker, counts
from sarcd.plant.motor import Motor, MotorParams
from sarcd.schema import option


@dataclass(frozen=True)
class PlantParams:
    motor: MotorParams = option(MotorParams(), doc="motor and friction")
    encoder: EncoderParams = option(EncoderParams(), doc="encoder and velocity estimate")
    rate_hz: float = option(20000.0, unit="Hz", ge=1000.0, le=1e6,
                            doc="integration rate of the plant (and of the drive's tracker)")
    current_limit: float = option(40.0, unit="A", gt=0.0, doc="drive current limit (clamp)")


class Feedback(NamedTuple):
    """What the drive reports: raw counts and its velocity estimate."""

    counts: int
    velocity: float


class Plant:
    """Advances the motor under a zero-order-held current and tracks what the drive sees."""

    def __init__(self, params: PlantParams, q0: float = 0.0) -> None:
        self.p = params
        self.motor = Motor(params.motor, q0=q0)
        self.h = 1.0 / params.rate_hz
        self.tracker = VelocityTracker(params.encoder)
        self.tracker.pos = (counts(params.encoder, q0) + 0.5) * params.encoder.rad_per_count
        self.time = 0.0
        self._carry = 0.0
        self.current = 0.0
        self._rad_per_count = params.encoder.rad_per_count

    def limit(self, current: float) -> float:
        lim = self.p.current_limit
        return lim if current > lim else -lim if current < -lim else current

    def advance(self, duration: float, current: float) -> None:
        """Hold ``current`` (clamped to the limit) for ``duration`` seconds of plant time.

        Durations that are not a whole number of plant steps carry the remainder to the next
        call, so a real-time caller with jittery wake-ups keeps exact time on average.
        """
        i = self.limit(current)
        self.current = i
        total = duration + self._carry
        n = int(total / self.h + 1e-9)
        self._carry = total - n * self.h
        motor, tracker, h = self.motor, self.tracker, self.h
        step, update, res = motor.step, tracker.update, self._rad_per_count
        floor = math.floor
        for _ in range(n):  # 20,000 a second in the emulator: counts() inlined
            step(h, i)
            update(floor(motor.q / res), h)
        self.time += n * h

    def feedback(self) -> Feedback:
        return Feedback(counts(self.p.encoder, self.motor.q), self.tracker.vel)
