"""Stick-slip friction of the paper's eq. (5), read as in shared/notes/paper-notes.md.

Slipping: tau_f = [tau_st + tau_p(q) - tau_e (1 - exp(-T0 |q'|))] sgn(q') + k_vis q',
with tau_p(q) = beta1 sin(beta2 q + beta3). Sticking is handled by the motor integrator.
``model: {kind: lugre}`` replaces the map by LuGre's dynamic friction (sarcd/plant/lugre.py),
whose steady state is this map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sarcd.plant.lugre import LugreParams
from sarcd.schema import Tagged, option


@dataclass(frozen=True)
class Hysteresis:
    """Remark 1: a different Stribeck curve while the speed magnitude is falling."""

    enabled: bool = option(False, doc="use tau_e_decel/T0_decel while decelerating")
    tau_e_decel: float = option(0.3, unit="A", ge=0.0, doc="Stribeck dip while decelerating")
    T0_decel: float = option(20.0, unit="s/rad", gt=0.0, doc="Stribeck decay while decelerating")
    speed_band: float = option(
        0.01, unit="rad/s", ge=0.0,
        doc="decelerating once the speed is this far below its peak, accelerating again once "
            "this far above its trough (without it the curves swap every step at low speed)")


@dataclass(frozen=True)
class Static:
    """The map below, with the motor's exact stick-slip switching at zero velocity."""


MODELS: dict[str, type] = {"static": Static, "lugre": LugreParams}


@dataclass(frozen=True)
class FrictionModel(Tagged):
    pass


@dataclass(frozen=True)
class FrictionParams:
    """True friction of the plant (Table I and Section 6 of the paper)."""

    tau_st: float = option(1.5, unit="A", ge=0.0, doc="Coulomb / breakaway level")
    k_vis: float = option(7.5, unit="A s/rad", ge=0.0, doc="viscous coefficient")
    tau_e: float = option(0.4, unit="A", ge=0.0, doc="Stribeck dip depth")
    T0: float = option(10.0, unit="s/rad", gt=0.0, doc="Stribeck decay, exp(-T0 |q'|)")
    beta: tuple[float, ...] = option(
        (0.35, 0.0, 0.5), unit="A, 1/rad, rad", length=3,
        doc="position-dependent friction beta1 sin(beta2 q + beta3)")
    hysteresis: Hysteresis = option(Hysteresis(), doc="friction hysteresis (Remark 1)")
    model: FrictionModel = option(FrictionModel("static", Static()), kinds=MODELS,
                                  doc="kind: static (the map) or lugre (dynamic, its parameters)")

    def __post_init__(self) -> None:
        if self.model.kind == "lugre" and self.hysteresis.enabled:
            raise ValueError("hysteresis is the static model's: LuGre has its own frictional lag")
        # A dip deeper than the lowest breakaway level would make friction push the motor.
        floor = self.tau_st - abs(self.beta[0])
        dips = [("tau_e", self.tau_e)]
        if self.hysteresis.enabled:
            dips.append(("hysteresis.tau_e_decel", self.hysteresis.tau_e_decel))
        for name, dip in dips:
            if dip > floor:
                raise ValueError(
                    f"{name} ({dip:g}) must not exceed tau_st - |beta1| ({floor:g}): friction "
                    "would reverse sign while slipping")


def breakaway(p: FrictionParams, q: float) -> float:
    """Largest torque static friction can hold at position q."""
    b1, b2, b3 = p.beta
    return p.tau_st + b1 * math.sin(b2 * q + b3)


def level(p: FrictionParams, q: float, speed: float, decelerating: bool = False) -> float:
    """Magnitude of the map without its viscous term: LuGre's g(v)."""
    tau_e, t0 = p.tau_e, p.T0
    if decelerating and p.hysteresis.enabled:
        tau_e, t0 = p.hysteresis.tau_e_decel, p.hysteresis.T0_decel
    return breakaway(p, q) - tau_e * (1.0 - math.exp(-t0 * speed))


def slipping(p: FrictionParams, q: float, v: float, decelerating: bool = False) -> float:
    """Friction torque while moving at v != 0."""
    return math.copysign(level(p, q, abs(v), decelerating), v) + p.k_vis * v


def residual(p: FrictionParams, tau_e_hat: float, t0_hat: float, q: float, v: float) -> float:
    """The uncancelled residual omega of eq. (14), for judging rho_hat (Fig. 10).

    It needs the true friction, so only the simulator can compute it; zero while stuck.
    """
    if v == 0.0:
        return 0.0
    b1, b2, b3 = p.beta
    speed = abs(v)
    inner = (tau_e_hat * math.exp(-t0_hat * speed) - p.tau_e * math.exp(-p.T0 * speed)
             - (tau_e_hat - p.tau_e))
    return math.copysign(1.0, v) * (inner - b1 * math.sin(b2 * q + b3))
