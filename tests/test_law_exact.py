"""The SARC law's adaptation, to the last digit, and its step after an overrun.

test_control.py checks directions; these check amounts, so an adaptation law that stops
(a drive of zero) or changes size fails here, without the slow simulations.
"""

from __future__ import annotations

import math
from dataclasses import replace

import hypothesis.strategies as st
import pytest
from hypothesis import given, settings

from sarcd import config
from sarcd.control import PDController, PDParams, Reference, SarcController, SarcParams
from sarcd.control.base import Output
from sarcd.control.sarc import SarcState
from sarcd.daemon import DaemonConfig


def two_steps(qdot: float, vd: float, dt: float = 1e-3):
    c = SarcController(SarcParams())
    ref = Reference(0.0, vd, 0.0)
    s0 = c.step(c.initial(), 0.0, 0.0, qdot, ref).state  # the first step only starts the clock
    return c.p, s0, c.step(s0, dt, 0.0, qdot, ref)


def test_psi_grows_by_omega2_x_abs_r_dt() -> None:
    p, s0, out = two_steps(qdot=0.3, vd=0.1)  # e = 0, r = q' - v = 0.2, above the dead-zone
    assert not out.saturated and out.r == pytest.approx(0.2)
    speed, dt = 0.3, 1e-3
    E = math.exp(-p.T0_hat * speed)
    x = (1.0, E, speed * E, speed * speed * E)  # (19): X = [1, E, |q'|E, |q'|^2 E]
    for k in range(4):
        assert out.state.psi[k] - s0.psi[k] == pytest.approx(dt * p.Omega2[k] * 0.2 * x[k],
                                                            rel=1e-9)
    assert out.state.psi[0] - s0.psi[0] == pytest.approx(1e-3)  # 1 ms * 5 * 0.2


def test_psi_holds_inside_its_dead_zone() -> None:
    p, s0, out = two_steps(qdot=0.13, vd=0.1)  # |r| = 0.03 < psi_deadzone 0.04
    assert abs(out.r) < p.safeguards.psi_deadzone
    assert out.state.psi == s0.psi


finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@pytest.mark.parametrize("law", ["sarc", "pd"])
@settings(max_examples=200, deadline=None)
@given(steps=st.lists(st.tuples(st.floats(1e-3, 0.5), finite, finite, finite, finite, finite),
                      min_size=1, max_size=30))
def test_a_large_step_after_an_overrun_stays_finite_and_bounded(law: str, steps: list) -> None:
    """After an overrun the law's dt is the skipped slots' worth (up to 0.5 s here: a stall far
    beyond any that does not trip FeedbackLost)."""
    cfg = replace(DaemonConfig(), controller=law)
    ctrl = config.make_controller(cfg)
    limit = cfg.sarc.current_limit if law == "sarc" else cfg.pd.current_limit
    g = cfg.sarc.safeguards
    state, t = ctrl.initial(), 0.0
    for dt, q, qdot, qd, vd, ad in steps:
        t += dt
        out = ctrl.step(state, t, q, qdot, Reference(qd, vd, ad))
        assert math.isfinite(out.current) and abs(out.current) <= limit
        est = ctrl.estimates(out.state)
        assert all(math.isfinite(v) for v in est.values())
        if law == "sarc":
            assert g.J_min <= est["J_hat"] <= g.J_max and est["tau_st_hat"] >= g.tau_st_min
            assert est["Bk_hat"] <= g.Bk_max
            assert all(0.0 <= est[f"psi{i}_hat"] <= g.psi_max for i in range(1, 5))
        state = out.state


def test_pd_step_exactly() -> None:
    c = PDController(PDParams())  # kp 10 A/rad, kd 2.5 A s/rad, limit 40 A
    out = c.step(None, 0.0, 0.1, 0.5, Reference(0.02, 0.1, 0.0))
    assert out.current == pytest.approx(-10.0 * 0.08 - 2.5 * 0.4, rel=1e-12)
    assert out.e == pytest.approx(0.08, rel=1e-12) and out.r == pytest.approx(0.4, rel=1e-12)
    assert out.state is None and math.isnan(out.rho)
    assert out.saturated is False and out.stuck is False
    for q, limit in ((10.0, -40.0), (-10.0, 40.0)):  # -kp e = -/+100 A: clamped
        out = c.step(None, 0.0, q, 0.0, Reference(0.0, 0.0, 0.0))
        assert out.current == limit and out.saturated is True and out.stuck is False


# -- one SARC step, every term against its own formula ---------------------------------------
# A state where every regressor, gain, sigma and leakage is nonzero and distinct, so that a
# term with the wrong sign, index or operand moves some output.
OMEGA1 = (20.0, 200.0, 300.0)  # J^, (B+k)^, tau_st^: all different, so an index slip shows
GUARDS = replace(SarcParams().safeguards, phi_sigma=0.003, psi_sigma=0.02,
                 tanh_gain_max=None, robust_slope_max=None)
STATE = dict(t_enable=0.3, t_prev=0.999, J=1.2, Bk=24.0, tau_st=1.1, psi=(0.1, 0.2, 0.3, 0.4))


def law(regressor: str = "desired", **guards: object) -> SarcController:
    g = replace(GUARDS, J_regressor=regressor, **guards)
    return SarcController(replace(SarcParams(), Omega1=OMEGA1, safeguards=g))


def state(stuck: bool = False, **fields: object) -> SarcState:
    return SarcState(**{**STATE, "stuck": stuck, **fields})


def by_hand(c: SarcController, s: SarcState, t: float, q: float, qdot: float,
            ref: Reference) -> dict:
    """The law written out from eqs. (6)-(19) and the safeguards, term by term."""
    p, g, ini = c.p, c.p.safeguards, c.p.initial
    dt = t - s.t_prev
    e = q - ref.q
    r = (qdot - ref.v) + p.lam * e                   # r = e' + lambda e
    v = ref.v - p.lam * e                            # v = qd' - lambda e
    vd = ref.a - p.lam * (qdot - ref.v)              # v' = qd'' - lambda e'
    threshold = g.stuck_release if s.stuck else g.stuck_velocity
    stuck = abs(qdot) < threshold
    sgn = 0.0 if stuck else (1.0 if qdot > 0 else -1.0)
    E = math.exp(-p.T0_hat * abs(qdot))
    X = (1.0, E, abs(qdot) * E, qdot * qdot * E)
    rho = sum(w * x for w, x in zip(s.psi, X, strict=True))
    gain = p.a + p.b * (t - s.t_enable)
    current = (s.J * vd + s.Bk * v + s.tau_st * sgn - p.tau_e_hat * (1.0 - E) * sgn
               - p.K_D * r - rho * p.K_T * math.tanh(gain * r))
    if stuck and v != 0.0:
        current += s.tau_st * (1.0 if v > 0 else -1.0)
    y_J = ref.a if g.J_regressor == "desired" else vd
    J = s.J + dt * (-p.Omega1[0] * y_J * r - g.phi_sigma * (s.J - ini.J))
    Bk = s.Bk + dt * (-p.Omega1[1] * v * r - g.phi_sigma * (s.Bk - ini.B_plus_kvis))
    tau_rate = p.k_tau * abs(r) if stuck else -p.Omega1[2] * sgn * r
    tau_st = s.tau_st + dt * (tau_rate - g.phi_sigma * (s.tau_st - ini.tau_st))
    drive = abs(r) if abs(r) > g.psi_deadzone else 0.0
    psi = tuple(w + dt * p.Omega2[k] * (drive * X[k] - g.psi_sigma * w)
                for k, w in enumerate(s.psi))
    return dict(current=current, e=e, r=r, rho=rho, stuck=stuck, J=J, Bk=Bk, tau_st=tau_st,
                psi=psi, t_enable=s.t_enable, t_prev=t)


def assert_step_is(out, want: dict) -> None:
    exact = dict(rel=1e-12, abs=1e-15)
    assert out.current == pytest.approx(want["current"], **exact)
    assert out.e == pytest.approx(want["e"], **exact) and out.r == pytest.approx(want["r"], **exact)
    assert out.rho == pytest.approx(want["rho"], **exact)
    assert out.stuck is want["stuck"] and out.state.stuck is want["stuck"]
    assert out.saturated is False
    st = out.state
    assert (st.t_enable, st.t_prev) == (want["t_enable"], want["t_prev"])
    for name in ("J", "Bk", "tau_st"):
        assert getattr(st, name) == pytest.approx(want[name], **exact), name
    for k in range(4):
        assert st.psi[k] == pytest.approx(want["psi"][k], **exact), f"psi{k + 1}"


MOVING = (1.0, 0.1, 0.05, Reference(0.05, 0.1, 0.5))  # t, q, q', ref: e 0.05, r 0.15, s = 1
STUCK = (1.0, 0.1, -0.003, Reference(0.05, 0.1, 0.5))  # |q'| under stuck_velocity


@pytest.mark.parametrize("regressor", ["desired", "v_dot"])
@pytest.mark.parametrize("was_stuck,step", [(False, MOVING), (True, STUCK), (False, STUCK)],
                         ids=["moving", "stuck", "sticking"])
def test_one_sarc_step_term_by_term(regressor: str, was_stuck: bool, step: tuple) -> None:
    c, s = law(regressor), state(was_stuck)
    want = by_hand(c, s, *step)
    assert want["r"] > GUARDS.psi_deadzone and want["e"] != 0.0  # every Psi^ is driven
    assert all(x != 0.0 for x in (want["J"] - s.J, want["Bk"] - s.Bk, want["tau_st"] - s.tau_st))
    assert_step_is(c.step(s, *step), want)


def test_the_stuck_state_breaks_away_along_v_and_only_with_v() -> None:
    c = law()
    t, q, _, ref = STUCK
    pushed = c.step(state(True), t, q, 0.0, ref)
    assert pushed.stuck and pushed.current == pytest.approx(
        by_hand(c, state(True), t, q, 0.0, ref)["current"], rel=1e-12)
    at_rest = Reference(q, 0.0, 0.0)  # e = 0 and qd' = 0: v = 0, no direction to push in
    out = c.step(state(True), t, q, 0.0, at_rest)
    assert out.stuck and out.current == 0.0  # every term is zero, and no push


def test_the_first_step_only_starts_the_clock() -> None:
    c = law()
    s0 = c.initial()
    out = c.step(s0, 2.5, 0.1, 0.05, MOVING[3])
    assert (out.state.t_enable, out.state.t_prev) == (2.5, 2.5)
    assert (out.state.J, out.state.Bk, out.state.tau_st, out.state.psi) == \
        (s0.J, s0.Bk, s0.tau_st, s0.psi)


def test_the_tanh_gain_grows_from_enable_not_from_zero() -> None:
    c = law()
    t, q, qdot, ref = MOVING
    for t_enable in (0.3, 0.7):
        s = state(t_enable=t_enable)
        assert c.step(s, t, q, qdot, ref).current == pytest.approx(
            by_hand(c, s, t, q, qdot, ref)["current"], rel=1e-12)


# -- the boundaries: at each threshold, and one float past it --------------------------------
def up(x: float) -> float:
    return math.nextafter(x, math.inf)


def down(x: float) -> float:
    return math.nextafter(x, -math.inf)


def test_the_stuck_detector_switches_at_its_thresholds_with_hysteresis() -> None:
    c = law()
    g = c.p.safeguards
    ref = Reference(0.0, 0.0, 0.0)

    def stuck_after(was: bool, qdot: float) -> bool:
        return c.step(state(was), 1.0, 0.0, qdot, ref).stuck

    assert stuck_after(False, down(g.stuck_velocity)) is True
    assert stuck_after(False, g.stuck_velocity) is False  # |q'| < stuck_velocity, strictly
    assert stuck_after(True, down(g.stuck_release)) is True
    assert stuck_after(True, g.stuck_release) is False  # |q'| < stuck_release, strictly
    between = 0.5 * (g.stuck_velocity + g.stuck_release)
    assert stuck_after(True, between) is True and stuck_after(False, between) is False
    assert stuck_after(True, -between) is True and stuck_after(False, -between) is False


def test_psi_is_driven_only_above_its_dead_zone() -> None:
    c = law(psi_sigma=0.0)
    dz = c.p.safeguards.psi_deadzone
    for qdot, driven in ((dz, False), (up(dz), True), (-dz, False), (-up(dz), True)):
        out = c.step(state(), 1.0, 0.0, qdot, Reference(0.0, 0.0, 0.0))  # r = q'
        assert abs(out.r) == abs(qdot)
        want = STATE["psi"][0] + 1e-3 * 5.0 * abs(qdot) if driven else STATE["psi"][0]
        assert out.state.psi[0] == pytest.approx(want, rel=1e-12, abs=0.0), qdot


def assert_half_gain(half: Output, free: Output, gain: float) -> None:
    """A cap at half the tanh gain changes the current by exactly the robust term's change."""
    robust = free.rho * 2.5 * (math.tanh(gain * free.r) - math.tanh(0.5 * gain * free.r))
    assert half.current - free.current == pytest.approx(robust, rel=1e-9)


def test_the_robust_slope_cap_leaves_the_gain_alone_exactly_at_the_cap() -> None:
    # rho^ 0.3075 and a gain of 11.500685: a pair whose cap, divided back by rho^ K_T, is not
    # the gain to the last bit, so dividing at equality would move the command
    t_enable = 0.699863
    s = state(t_enable=t_enable, psi=(0.3075, 0.0, 0.0, 0.0))
    t, q, qdot, ref = MOVING
    free = law().step(s, t, q, qdot, ref)
    gain = 10.0 + 5.0 * (t - t_enable)
    at_cap = free.rho * 2.5 * gain
    assert law(robust_slope_max=at_cap).step(s, t, q, qdot, ref) == free
    assert at_cap / (free.rho * 2.5) != gain
    assert_half_gain(law(robust_slope_max=0.5 * at_cap).step(s, t, q, qdot, ref), free, gain)


def test_the_tanh_gain_cap() -> None:
    t, q, qdot, ref = MOVING
    s = state()
    gain = 10.0 + 5.0 * (t - STATE["t_enable"])
    free = law().step(s, t, q, qdot, ref)
    assert law(tanh_gain_max=gain).step(s, t, q, qdot, ref) == free
    assert_half_gain(law(tanh_gain_max=0.5 * gain).step(s, t, q, qdot, ref), free, gain)


def test_the_current_clamp_both_ways() -> None:
    t, q, qdot, ref = MOVING
    s = state()
    raw = law().step(s, t, q, qdot, ref).current
    assert raw < 0.0
    for lim, current, saturated in ((-raw, raw, False), (down(-raw), -down(-raw), True),
                                    (abs(raw) / 2, raw / 2, True)):
        out = replace_limit(lim).step(s, t, q, qdot, ref)
        assert (out.current, out.saturated) == (current, saturated), lim
        frozen = out.state if saturated else None  # anti-windup: the estimates hold
        if frozen is not None:
            assert (frozen.J, frozen.Bk, frozen.tau_st, frozen.psi) == \
                (s.J, s.Bk, s.tau_st, s.psi)
    flipped = Reference(0.15, 0.1, -0.5)  # the other sign: clamped to +lim
    raw_pos = law().step(s, t, q, qdot, flipped).current
    assert raw_pos > 0.0
    out = replace_limit(raw_pos / 2).step(s, t, q, qdot, flipped)
    assert (out.current, out.saturated) == (raw_pos / 2, True)


def replace_limit(lim: float) -> SarcController:
    c = law()
    return SarcController(replace(c.p, current_limit=lim))


@pytest.mark.parametrize("field,value,guard,bound", [
    ("J", 10.0, "J_max", 10.0), ("J", 0.05, "J_min", 0.05), ("Bk", 100.0, "Bk_max", 100.0),
    ("tau_st", 0.0, "tau_st_min", 0.0)])
def test_each_projection_holds_its_estimate_at_its_bound(field: str, value: float, guard: str,
                                                         bound: float) -> None:
    """From the bound, an update that pushes past it ends on the bound; with the bound off
    (null) the same update goes past."""
    t, q, qdot, ref = MOVING
    # Which way the step pushes: (B+k)^ and J^ rise when v r < 0 resp. qd'' r < 0; tau_st^
    # falls when s r > 0. Each reference below pushes the estimate past its bound.
    refs = {"J_max": Reference(0.05, 0.1, -0.5), "J_min": ref,
            "Bk_max": Reference(0.05, 0.1, 0.5), "tau_st_min": ref}
    s = state(**{field: value})
    held = law().step(s, t, q, qdot, refs[guard]).state
    free = law(**{guard: None}).step(s, t, q, qdot, refs[guard]).state
    assert getattr(held, field) == bound
    assert getattr(free, field) != bound and (getattr(free, field) > bound) == \
        guard.endswith("max")


def test_psi_projection_caps_each_weight() -> None:
    t, q, qdot, ref = MOVING
    top = SarcParams().safeguards.psi_max
    s = state(psi=(top, top, top, top))
    held = law(psi_sigma=0.0).step(s, t, q, qdot, ref).state
    free = law(psi_sigma=0.0, psi_max=None).step(s, t, q, qdot, ref).state
    assert held.psi == (top, top, top, top)
    assert all(w > top for w in free.psi)
