"""LuGre dynamic friction (Canudas de Wit, Olsson, Astrom, Lischinsky, IEEE TAC 1995).

One bristle state z (rad of presliding deflection):

    dz/dt = v - sigma0 |v| z / g(q, v),    F = sigma0 z + sigma1(v) dz/dt + sigma2 v

g is the magnitude of the static map (breakaway level minus the Stribeck dip, the caller's
``level``) and sigma2 its viscous term, so that at constant velocity z settles at g sgn(v) / sigma0
and F equals the static map. sigma1(v) = sigma1 exp(-(v / vd)^2) when ``sigma1_velocity`` (vd) is
set, as in "LuGre revisited" (Astrom, Canudas de Wit 2008), so the bristle damping acts in
presliding only.

Numerics. Over one plant step the velocity is held constant (between its old and new value, see
:func:`step`); then z relaxes exponentially to its steady state and is integrated exactly,
whatever sigma0 |v| h / g is. The friction over the step is that exact solution's mean, and it
enters the momentum balance implicitly (the new velocity appears on both sides, linearly), so the
stiff spring sigma0 and the damping sigma1 + sigma2 + B can never make the step unstable. The
relaxation rate depends on |v|; it is taken from a predictor and then from the corrected
velocity. Position moves with the held velocity, as z does, so presliding springs back exactly.
There is no stick/slip switch: sticking is the bristle spring holding the load.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

from sarcd.schema import option

# Slower than this is stuck whatever the bristle does: a count (16384/rev) in 4 s.
CREEP_VELOCITY = 1e-4  # rad/s
# A g this small is "no Coulomb friction"; it keeps sigma0 |v| / g finite.
G_FLOOR = 1e-9  # A


@dataclass(frozen=True)
class LugreParams:
    """The dynamic parameters; g(v) and sigma2 come from the static friction parameters.

    sigma0 = 1000 A/rad puts the steady bristle deflection g / sigma0 at 1.67e-3 rad, 4.3 counts
    of the 16384-count encoder at the default breakaway level (1.668 A): presliding the drive can
    see, a few counts, and still 60x smaller than the paper's 0.1 rad motion. sigma1 = 45 A s/rad
    is the 1995 paper's sqrt(sigma0 J) for J = 2: with B + k_vis, a presliding damping ratio of
    0.7. It fades above vd = 0.03 rad/s (creep under PD is 0.01 rad/s, the Stribeck velocity
    1/T0 is 0.1): held constant, sigma1 dz/dt made friction overshoot to 4.8 A (2.9x breakaway)
    as the paper's run leaves presliding at each reversal.
    """

    sigma0: float = option(1000.0, unit="A/rad", ge=1.0, le=1e8,
                           doc="bristle stiffness (presliding: F / sigma0 rad)")
    sigma1: float = option(45.0, unit="A s/rad", ge=0.0, le=1e5,
                           doc="bristle damping")
    sigma1_velocity: float | None = option(
        0.03, unit="rad/s", gt=0.0, le=100.0,
        doc="vd: damping sigma1 exp(-(v/vd)^2); null = constant sigma1")


class Bristle(NamedTuple):
    z: float         # rad, at the end of the step
    friction: float  # A, mean over the step


class Step(NamedTuple):
    q: float
    v: float
    z: float
    friction: float  # A, mean over the step


def _relaxation(x: float) -> tuple[float, float, float]:
    """exp(-x), phi = (1 - exp(-x)) / x and psi = (1 - phi) / x, accurate from x = 0 up."""
    if x < 1e-4:
        return 1.0 - x + 0.5 * x * x, 1.0 - 0.5 * x + x * x / 6.0, 0.5 - x / 6.0 + x * x / 24.0
    phi = -math.expm1(-x) / x
    return math.exp(-x), phi, (1.0 - phi) / x


def damping(p: LugreParams, speed: float) -> float:
    vd = p.sigma1_velocity
    return p.sigma1 if vd is None else p.sigma1 * math.exp(-(speed / vd) ** 2)


def sticking(p: LugreParams, g: float, z: float, v: float) -> bool:
    """More than half of the motion goes into the bristle (dz/dt / v > 1/2), or the motor
    creeps slower than CREEP_VELOCITY.

    There is no exact zero velocity to count: while it sticks, the motor creeps in presliding
    (by 0.01 rad/s under the paper's PD). On the paper's PD run this counts 2.52 s stuck, where
    the static model is at exactly zero velocity for 2.21 s.
    """
    return abs(v) < CREEP_VELOCITY or p.sigma0 * (z if v > 0.0 else -z) < 0.5 * g


def bristle(p: LugreParams, g: float, sigma2: float, z: float, v: float, h: float) -> Bristle:
    """z after h seconds at constant velocity v, and the mean friction over them (exact)."""
    s0 = p.sigma0
    a = s0 * abs(v) / max(g, G_FLOOR)
    e, phi, psi = _relaxation(a * h)
    # z(t) = z e^(-a t) + v (1 - e^(-a t)) / a: its mean over h is z phi + v h psi, and the
    # mean of dz/dt is phi (v - a z).
    friction = s0 * (z * phi + v * h * psi) + damping(p, abs(v)) * phi * (v - a * z) + sigma2 * v
    return Bristle(z * e + v * h * phi, friction)


def step(p: LugreParams, level: Callable[[float, float], float], J: float, B: float,
         sigma2: float, q: float, v: float, z: float, i: float, h: float) -> Step:
    """Advance J v' = i - B v - F over h with the bristle integrated exactly.

    ``level(q, speed)`` is g, the static map's magnitude (A). The step holds the velocity at
    u = theta w + (1 - theta) v between the old v and the new w. The mean friction of
    :func:`bristle` is linear in u, F = c0 + c1 u with c1 > 0, so the momentum balance
    J (w - v) = h (i - B u - F) is solved for u in closed form. theta = 1/2 (second order)
    unless the damping is stiff for this step, h (B + c1) / J = s > 2; then theta = 1 - 1/s,
    which damps the velocity in one step instead of letting it alternate.
    """
    s0 = p.sigma0
    speed = abs(v)
    for _ in range(2):  # the predictor's speed, then the corrected one, sets the relaxation rate
        a = s0 * speed / max(level(q, speed), G_FLOOR)
        _, phi, psi = _relaxation(a * h)
        s1 = damping(p, speed)
        c0 = z * phi * (s0 - s1 * a)
        k = B + s0 * h * psi + s1 * phi + sigma2
        theta = max(0.5, 1.0 - J / (h * k))
        u = (J * v / theta + h * (i - c0)) / (J / theta + h * k)
        speed = abs(u)
    b = bristle(p, level(q, speed), sigma2, z, u, h)
    return Step(q + h * u, v + (u - v) / theta, b.z, b.friction)
