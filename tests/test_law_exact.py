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
