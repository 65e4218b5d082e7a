"""Reference trajectories qd(t), qd'(t), qd''(t): pure functions of time.

The YAML section is tagged by ``kind``; the other keys are the fields of that kind's dataclass,
so a key that belongs to another kind is an error rather than silently ignored. Each kind's
dataclass makes its own reference (``reference()``), so :func:`make` needs no list of kinds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sarcd.control.base import Reference
from sarcd.schema import Tagged, build_tagged, option


@dataclass(frozen=True)
class Cosine:
    """qd = amplitude cos(omega t) + offset; the paper uses 0.2 cos(5t) - 0.2."""

    amplitude: float = option(0.2, unit="rad", doc="amplitude")
    omega: float = option(5.0, unit="rad/s", ge=0.0, doc="angular frequency")
    offset: float = option(-0.2, unit="rad", doc="constant offset")

    def reference(self) -> Callable[[float], Reference]:
        return _harmonic(self.amplitude, self.omega, self.offset, 0.0)


@dataclass(frozen=True)
class Sine:
    """qd = amplitude sin(omega t) + offset."""

    amplitude: float = option(0.2, unit="rad", doc="amplitude")
    omega: float = option(1.0, unit="rad/s", ge=0.0, doc="angular frequency")
    offset: float = option(0.0, unit="rad", doc="constant offset")

    def reference(self) -> Callable[[float], Reference]:
        return _harmonic(self.amplitude, self.omega, self.offset, -0.5 * math.pi)


@dataclass(frozen=True)
class Step:
    """A step of ``height`` at ``t_start``, smoothed by a quintic ramp of ``ramp`` seconds."""

    height: float = option(0.1, unit="rad", doc="step height")
    t_start: float = option(0.5, unit="s", ge=0.0, doc="when the ramp starts")
    ramp: float = option(0.2, unit="s", gt=0.0, doc="ramp duration (zero velocity at both ends)")

    def reference(self) -> Callable[[float], Reference]:
        return _step(self)


@dataclass(frozen=True)
class Trapezoid:
    """A point-to-point move with a trapezoidal velocity profile, optionally back and forth."""

    distance: float = option(1.0, unit="rad", doc="move length (sign gives direction)")
    v_max: float = option(1.0, unit="rad/s", gt=0.0, doc="cruise velocity")
    a_max: float = option(4.0, unit="rad/s^2", gt=0.0, doc="acceleration and deceleration")
    t_start: float = option(0.5, unit="s", ge=0.0, doc="when the first move starts")
    dwell: float = option(0.5, unit="s", ge=0.0, doc="rest between moves")
    repeat: bool = option(False, doc="move back and forth forever instead of once")

    def reference(self) -> Callable[[float], Reference]:
        return _trapezoid(self)


# The registry: a new kind is a dataclass with a ``reference()`` and one line here.
KINDS: dict[str, type] = {"cosine": Cosine, "sine": Sine, "step": Step, "trapezoid": Trapezoid}


@dataclass(frozen=True)
class TrajectorySpec(Tagged):
    pass


def parse(data: Any, source: str = "<config>", prefix: str = "trajectory") -> TrajectorySpec:
    return build_tagged(TrajectorySpec, KINDS, data, source, prefix)


PAPER = TrajectorySpec("cosine", Cosine())


def make(spec: TrajectorySpec) -> Callable[[float], Reference]:
    """qd(t), qd'(t), qd''(t) of a parsed section, as one function of time."""
    return spec.params.reference()


def _harmonic(amp: float, w: float, off: float, phase: float) -> Callable[[float], Reference]:
    def ref(t: float) -> Reference:
        x = w * t + phase
        c = math.cos(x)
        return Reference(amp * c + off, -amp * w * math.sin(x), -amp * w * w * c)
    return ref


def _step(p: Step) -> Callable[[float], Reference]:
    def ref(t: float) -> Reference:
        x = (t - p.t_start) / p.ramp
        if x <= 0.0:
            return Reference(0.0, 0.0, 0.0)
        if x >= 1.0:
            return Reference(p.height, 0.0, 0.0)
        # Quintic smoothstep: zero velocity and acceleration at both ends.
        s = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
        ds = 30.0 * x * x * (1.0 - x) ** 2 / p.ramp
        dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / p.ramp**2
        return Reference(p.height * s, p.height * ds, p.height * dds)
    return ref


def _trapezoid(p: Trapezoid) -> Callable[[float], Reference]:
    dist = abs(p.distance)
    ta = p.v_max / p.a_max
    if dist < p.v_max * ta:  # never reaches cruise: triangular profile
        ta = math.sqrt(dist / p.a_max)
    vpk = p.a_max * ta
    tc = dist / vpk - ta if vpk > 0 else 0.0
    move = 2.0 * ta + tc
    sign = math.copysign(1.0, p.distance)

    def one_move(u: float) -> tuple[float, float, float]:
        if u <= 0.0:
            return 0.0, 0.0, 0.0
        if u < ta:
            return 0.5 * p.a_max * u * u, p.a_max * u, p.a_max
        if u < ta + tc:
            return 0.5 * vpk * ta + vpk * (u - ta), vpk, 0.0
        if u < move:
            d = move - u
            return dist - 0.5 * p.a_max * d * d, p.a_max * d, -p.a_max
        return dist, 0.0, 0.0

    def ref(t: float) -> Reference:
        u = t - p.t_start
        if not p.repeat or u <= 0.0:
            x, v, a = one_move(u)
            return Reference(sign * x, sign * v, sign * a)
        half = move + p.dwell
        k, w = divmod(u, half)
        x, v, a = one_move(w)
        if int(k) % 2 == 1:  # the return leg
            return Reference(sign * (dist - x), -sign * v, -sign * a)
        return Reference(sign * x, sign * v, sign * a)
    return ref
