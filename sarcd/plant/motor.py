"""The DC motor of eq. (4), J q'' + B q' + tau_f = i, with exact stick-slip switching.

Slipping is integrated with Heun's method with the friction direction fixed over a step. A step
in which the velocity would cross zero is split at the crossing (found by linear interpolation):
there the motor sticks if the applied current is within the breakaway level at that position,
or slips on in the direction of the current. No Karnopp band is needed, and the sticking time
does not depend on the step size (tested).

With ``friction.model.kind: lugre`` the step is sarcd/plant/lugre.py's instead: no switching,
the bristle holds the motor while it sticks.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from sarcd.plant import lugre
from sarcd.plant.friction import FrictionParams, breakaway, level, slipping
from sarcd.schema import option


@dataclass(frozen=True)
class MotorParams:
    """Rigid-body parameters, in the paper's units (divided by the torque constant)."""

    J: float = option(2.0, unit="A s^2/rad", gt=0.0, doc="inertia J = J_m / k_m")
    B: float = option(10.0, unit="A s/rad", ge=0.0, doc="back-emf damping B = k_b / R")
    friction: FrictionParams = option(FrictionParams(), doc="stick-slip friction")


class Motor:
    """Motor state (q, q') advanced by fixed sub-steps under a held current."""

    def __init__(self, params: MotorParams, q0: float = 0.0, v0: float = 0.0) -> None:
        self.p = params
        self.q = q0
        self.v = v0
        self.decelerating = False
        self._hysteresis = params.friction.hysteresis.enabled
        self._turn_speed = 0.0  # the peak (accelerating) or trough (decelerating) speed so far
        self.current = 0.0
        self.z = 0.0  # LuGre's bristle deflection (rad)
        model = params.friction.model
        self._lugre: lugre.LugreParams | None = model.params if model.kind == "lugre" else None
        self._lugre_friction = 0.0
        self._level = functools.partial(level, params.friction)
        # The parameters _accel reads 40,000 times a second in the emulator, read once here;
        # the arithmetic is breakaway()'s and level()'s, in the same order.
        f = params.friction
        self._beta = (f.tau_st, *f.beta)
        self._stribeck = (f.tau_e, f.T0)
        self._stribeck_decel = (f.hysteresis.tau_e_decel, f.hysteresis.T0_decel)
        self._damping = params.B + f.k_vis

    def _accel(self, q: float, v: float, i: float, s: float) -> float:
        tau_e, t0 = self._stribeck_decel if self.decelerating and self._hysteresis else \
            self._stribeck
        speed = s * v if s * v > 0.0 else 0.0
        tau_st, b1, b2, b3 = self._beta
        level = tau_st + b1 * math.sin(b2 * q + b3) - tau_e * (1.0 - math.exp(-t0 * speed))
        return (i - self._damping * v - s * level) / self.p.J

    def step(self, h: float, i: float) -> None:
        """Advance by h seconds with current i applied."""
        self.current = i
        if self._lugre is not None:
            p = self.p
            self.q, self.v, self.z, self._lugre_friction = lugre.step(
                self._lugre, self._level, p.J, p.B, p.friction.k_vis, self.q, self.v, self.z,
                i, h)
            return
        for _ in range(3):  # at most: slip to a stop, break away the other way
            h = self._step(h, i)
            if h <= 0.0:
                return

    def _step(self, h: float, i: float) -> float:
        """One integration segment; returns the time left after a velocity reversal."""
        q, v = self.q, self.v
        if v == 0.0:
            if abs(i) <= breakaway(self.p.friction, q):
                return 0.0
            s = math.copysign(1.0, i)
        else:
            s = math.copysign(1.0, v)
        a1 = self._accel(q, v, i, s)
        vp = v + h * a1
        a2 = self._accel(q + h * v, vp, i, s)
        vn = v + 0.5 * h * (a1 + a2)
        if s * vn > 0.0:
            if self._hysteresis:
                self._track_acceleration(s * vn)
            self.q = q + 0.5 * h * (v + vn)
            self.v = vn
            return 0.0
        # The velocity reaches zero inside this segment: stop exactly there.
        tc = h * v / (v - vn) if v != vn else 0.0
        self.q = q + 0.5 * v * tc
        self.v = 0.0
        self.decelerating = False
        self._turn_speed = 0.0
        return h - tc if tc > 0.0 else 0.0

    def _track_acceleration(self, speed: float) -> None:
        """Switch between the hysteresis curves only past a speed band (a Schmitt trigger).

        At low speed the decelerating curve has the lower friction, so switching on the sign
        of the acceleration alone swapped the curves every step.
        """
        band = self.p.friction.hysteresis.speed_band
        if self.decelerating and speed > self._turn_speed + band:
            self.decelerating, self._turn_speed = False, speed
        elif not self.decelerating and speed < self._turn_speed - band:
            self.decelerating, self._turn_speed = True, speed
        else:
            extreme = min if self.decelerating else max
            self._turn_speed = extreme(self._turn_speed, speed)

    @property
    def stuck(self) -> bool:
        if self._lugre is not None:
            g = level(self.p.friction, self.q, abs(self.v))
            return lugre.sticking(self._lugre, g, self.z, self.v)
        return self.v == 0.0 and abs(self.current) <= breakaway(self.p.friction, self.q)

    @property
    def friction(self) -> float:
        """Friction torque now: equal to the applied current while stuck."""
        if self._lugre is not None:
            return self._lugre_friction
        if self.v == 0.0:
            fs = breakaway(self.p.friction, self.q)
            return max(-fs, min(fs, self.current))
        return slipping(self.p.friction, self.q, self.v, self.decelerating)
