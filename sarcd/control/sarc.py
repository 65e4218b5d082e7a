"""The smooth adaptive robust controller (SARC), eqs. (6)-(12) and (16)-(19) of the paper.

    e = q - qd,  v = qd' - lambda e,  r = q' - v
    i = J^ v' + (B+k)^ v + tau_st^ s - tau_e^ (1 - exp(-T0^ |q'|)) s
        + [while stuck] tau_st^ sgn(v)
        - K_D r - rho^ K_T tanh(g(t) r),       g(t) = a + b t,  rho^ = X Psi^
    Phi^' = -Omega1 Y^T r,  Y = [v', v, s]      (12)
    Psi^' = Omega2 X^T |r|,  X = [1, E, |q'|E, |q'|^2 E],  E = exp(-T0^ |q'|)   (19)
    while stuck: tau_st^' = k_tau |r|           (10)

s = sgn(q') outside the "stuck" band and 0 inside it. The signs make the Lyapunov function (21)
decrease (derivation in shared/notes/paper-notes.md). The printed breakaway term does nothing,
so the one used here pushes along the reference velocity while stuck, where r = -v.

The safeguards a sampled loop needs are options (``Safeguards``); the ``paper`` preset turns
them off. One changes a regressor: J^ adapts on qd'' rather than v' = qd'' - lambda e' by
default, because -v' r holds +lambda e'^2, which turns zero-mean velocity noise into a steady
climb of J^ wherever the motion does not excite it (the slow soak: J^ to 161 in an hour).
Adaptation is integrated with forward Euler over the time since the previous step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from sarcd.control.base import Output, Reference
from sarcd.schema import option


@dataclass(frozen=True)
class Initial:
    """A-priori estimates (Table I, "Estimates" row)."""

    J: float = option(1.0, unit="A s^2/rad", gt=0.0, doc="initial J^")
    B_plus_kvis: float = option(25.0, unit="A s/rad", doc="initial (B+k_vis)^ = 20 + 5")
    tau_st: float = option(1.0, unit="A", doc="initial tau_st^")
    Psi: tuple[float, ...] = option((0.0, 0.0, 0.0, 0.0), length=4, ge=0.0,
                                    unit="A, A, A s/rad, A s^2/rad^2",
                                    doc="initial bounding-function weights alpha1..alpha4")


@dataclass(frozen=True)
class Safeguards:
    """What a sampled, quantised loop needs beyond the paper (see the notes, items 1-7)."""

    tanh_gain_max: float | None = option(
        60.0, unit="s/rad", gt=0.0,
        doc="cap on a + b t (reached at 10 s with a=10, b=5); null = unbounded (paper). "
            "Time counts from enable")
    robust_slope_max: float | None = option(
        50.0, unit="A s/rad", gt=0.0,
        doc="cap on the robust term's slope at r = 0, rho^ K_T (a + b t): beyond the velocity "
            "estimate's bandwidth that slope turns noise on r into a limit cycle that drives "
            "Psi^ up; null = uncapped (paper)")
    phi_sigma: float = option(
        0.003, unit="1/s", ge=0.0,
        doc="leakage of J^, (B+k)^, tau_st^ towards their initial values: "
            "Phi' = -Omega1 Y r - phi_sigma (Phi^ - Phi^(0)). Where the motion does not excite "
            "them (a slow reference) Phi^ otherwise wanders without limit; 0 = off (paper)")
    psi_sigma: float = option(
        0.0, unit="rad/s", ge=0.0,
        doc="sigma-modification leakage: Psi' = Omega2 (X |r| - sigma Psi); 0 = off (paper)")
    psi_max: float | None = option(
        5.0, unit="(per weight)", gt=0.0,
        doc="projection bound on each Psi weight; null = unbounded (paper)")
    psi_deadzone: float = option(
        0.04, unit="rad/s", ge=0.0,
        doc="|r| below which Psi is not driven up: above the noise floor of r, so noise cannot "
            "ratchet rho^ up (leakage, if any, still acts); 0 = paper")
    tau_st_min: float | None = option(
        0.0, unit="A",
        doc="lower bound on tau_st^ (a breakaway level is never negative); null = paper")
    J_min: float | None = option(0.05, unit="A s^2/rad", gt=0.0,
                                 doc="lower bound on J^ (a positive inertia); null = paper")
    J_max: float | None = option(
        10.0, unit="A s^2/rad", gt=0.0,
        doc="upper bound on J^ (projection onto the inertia the machine can have); null = paper")
    Bk_max: float | None = option(
        100.0, unit="A s/rad", gt=0.0,
        doc="upper bound on (B+k)^ (projection); null = paper")
    J_regressor: str = option(
        "desired", choices=("desired", "v_dot"),
        doc="what J^ adapts on: desired = the reference acceleration qd'' (noise-free); "
            "v_dot = the paper's v' = qd'' - lambda e', whose product with r holds "
            "lambda e'^2 and so turns velocity noise into a steady climb of J^")
    stuck_velocity: float = option(
        0.005, unit="rad/s", ge=0.0,
        doc="|q'| below this counts as stuck (q' = 0 cannot be tested on a sampled encoder)")
    stuck_release: float = option(
        0.01, unit="rad/s", ge=0.0, doc="|q'| above this leaves the stuck state (hysteresis)")
    freeze_on_saturation: bool = option(
        True, doc="hold the estimates while the command is clamped (anti-windup)")

    def __post_init__(self) -> None:
        if self.stuck_release < self.stuck_velocity:
            raise ValueError("stuck_release must be at least stuck_velocity")
        if self.J_min is not None and self.J_max is not None and self.J_max < self.J_min:
            raise ValueError("J_max must be at least J_min")


PAPER_SAFEGUARDS = Safeguards(tanh_gain_max=None, robust_slope_max=None, phi_sigma=0.0,
                              psi_sigma=0.0, psi_max=None, psi_deadzone=0.0,
                              tau_st_min=None, J_min=None, J_max=None, Bk_max=None,
                              J_regressor="v_dot", freeze_on_saturation=False)


@dataclass(frozen=True)
class SarcParams:
    lam: float = option(4.0, unit="1/s", gt=0.0, doc="sliding-surface slope lambda")
    K_D: float = option(2.5, unit="A s/rad", gt=0.0, doc="linear feedback on r")
    K_T: float = option(2.5, gt=1.0, doc="robust gain multiplier, must exceed 1")
    a: float = option(10.0, unit="s/rad", gt=0.0, doc="tanh slope at enable")
    b: float = option(5.0, unit="1/rad", ge=0.0, doc="tanh slope growth per second")
    Omega1: tuple[float, ...] = option((20.0, 200.0, 200.0), length=3, ge=0.0,
                                       doc="adaptation gains for J^, (B+k)^, tau_st^")
    Omega2: tuple[float, ...] = option((5.0, 50.0, 500.0, 5000.0), length=4, ge=0.0,
                                       doc="adaptation gains for Psi^")
    k_tau: float = option(10.0, unit="A s/rad", ge=0.0, doc="breakaway adaptation gain (10)")
    tau_e_hat: float = option(0.35, unit="A", ge=0.0, doc="fixed Stribeck depth estimate")
    T0_hat: float = option(30.0, unit="s/rad", gt=0.0, doc="fixed Stribeck decay estimate")
    current_limit: float = option(40.0, unit="A", gt=0.0, doc="command clamp")
    initial: Initial = option(Initial(), doc="a-priori estimates")
    safeguards: Safeguards = option(Safeguards(), doc="sampled-loop safeguards")


class SarcState(NamedTuple):
    t_enable: float | None
    t_prev: float
    J: float
    Bk: float
    tau_st: float
    psi: tuple[float, float, float, float]
    stuck: bool


class SarcController:
    ESTIMATES = ("J_hat", "Bk_hat", "tau_st_hat", "psi1_hat", "psi2_hat", "psi3_hat", "psi4_hat")

    def __init__(self, params: SarcParams) -> None:
        self.p = params
        self._J_on_desired = params.safeguards.J_regressor == "desired"

    def initial(self) -> SarcState:
        ini = self.p.initial
        return SarcState(None, 0.0, ini.J, ini.B_plus_kvis, ini.tau_st,
                         tuple(ini.Psi), True)  # type: ignore[arg-type]

    def estimates(self, state: SarcState) -> dict[str, float]:
        return dict(zip(self.ESTIMATES, (state.J, state.Bk, state.tau_st, *state.psi),
                        strict=True))

    def step(self, state: SarcState, t: float, q: float, qdot: float, ref: Reference) -> Output:
        p = self.p
        g = p.safeguards
        if state.t_enable is None:
            t_enable, dt = t, 0.0
        else:
            t_enable, dt = state.t_enable, t - state.t_prev
        lam = p.lam
        e = q - ref.q
        ed = qdot - ref.v
        v = ref.v - lam * e
        vd = ref.a - lam * ed
        r = ed + lam * e

        speed = abs(qdot)
        stuck = speed < (g.stuck_release if state.stuck else g.stuck_velocity)
        s = 0.0 if stuck else math.copysign(1.0, qdot)
        E = math.exp(-p.T0_hat * speed)
        psi1, psi2, psi3, psi4 = state.psi
        x3 = speed * E
        x4 = speed * x3
        rho = psi1 + psi2 * E + psi3 * x3 + psi4 * x4

        gain = p.a + p.b * (t - t_enable)
        if g.tanh_gain_max is not None and gain > g.tanh_gain_max:
            gain = g.tanh_gain_max
        slope_max = g.robust_slope_max
        if slope_max is not None and rho * p.K_T * gain > slope_max:
            gain = slope_max / (rho * p.K_T)
        J, Bk, tau_st = state.J, state.Bk, state.tau_st
        raw = (J * vd + Bk * v + tau_st * s - p.tau_e_hat * (1.0 - E) * s
               - p.K_D * r - rho * p.K_T * math.tanh(gain * r))
        if stuck and v != 0.0:
            raw += tau_st * math.copysign(1.0, v)
        lim = p.current_limit
        i = lim if raw > lim else -lim if raw < -lim else raw
        saturated = i != raw

        if dt > 0.0 and not (saturated and g.freeze_on_saturation):
            o1, o2 = p.Omega1, p.Omega2
            ini = p.initial
            leak = g.phi_sigma
            J -= dt * (o1[0] * (ref.a if self._J_on_desired else vd) * r
                       + leak * (J - ini.J))
            Bk -= dt * (o1[1] * v * r + leak * (Bk - ini.B_plus_kvis))
            ar = abs(r)
            tau_drive = p.k_tau * ar if stuck else -o1[2] * s * r
            tau_st += dt * (tau_drive - leak * (tau_st - ini.tau_st))
            drive = ar if ar > g.psi_deadzone else 0.0
            sig = g.psi_sigma
            psi1 += dt * o2[0] * (drive - sig * psi1)
            psi2 += dt * o2[1] * (drive * E - sig * psi2)
            psi3 += dt * o2[2] * (drive * x3 - sig * psi3)
            psi4 += dt * o2[3] * (drive * x4 - sig * psi4)
            if g.psi_max is not None:
                top = g.psi_max
                psi1, psi2, psi3, psi4 = (min(psi1, top), min(psi2, top), min(psi3, top),
                                          min(psi4, top))
            if g.tau_st_min is not None:
                tau_st = max(tau_st, g.tau_st_min)
            if g.J_min is not None:
                J = max(J, g.J_min)
            if g.J_max is not None:
                J = min(J, g.J_max)
            if g.Bk_max is not None:
                Bk = min(Bk, g.Bk_max)
        new = SarcState(t_enable, t, J, Bk, tau_st, (psi1, psi2, psi3, psi4), stuck)
        return Output(i, new, e, r, rho, saturated, stuck)
