"""The SARC law and the PD baseline as pure functions."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from sarcd.control import PDController, PDParams, Reference, SarcController, SarcParams
from sarcd.control.sarc import PAPER_SAFEGUARDS, Safeguards

REF0 = Reference(0.0, 0.0, 0.0)


def test_step_is_pure() -> None:
    c = SarcController(SarcParams())
    s0 = c.initial()
    s1 = c.step(s0, 0.0, 0.0, 0.0, REF0).state
    a = c.step(s1, 0.001, 0.01, 0.2, Reference(0.0, 0.1, 0.0))
    b = c.step(s1, 0.001, 0.01, 0.2, Reference(0.0, 0.1, 0.0))
    assert a == b
    assert s1 == c.step(s0, 0.0, 0.0, 0.0, REF0).state


def test_feedback_opposes_error() -> None:
    c = SarcController(SarcParams())
    s = c.initial()
    out = c.step(s, 0.0, 0.01, 0.5, REF0)  # ahead of the reference and moving away
    assert out.current < 0.0
    assert out.r == pytest.approx(0.5 + 4.0 * 0.01)


def test_feedforward_of_linear_terms() -> None:
    # On the reference (e = 0), moving: i = J v' + (B+k) v + tau_st - Stribeck comp - 0.
    p = SarcParams()
    c = SarcController(p)
    s = c.initial()
    ref = Reference(0.0, 0.5, 2.0)
    out = c.step(s, 0.0, 0.0, 0.5, ref)
    E = math.exp(-p.T0_hat * 0.5)
    expect = 1.0 * 2.0 + 25.0 * 0.5 + 1.0 - 0.35 * (1 - E)
    assert out.current == pytest.approx(expect)


def test_breakaway_push_while_stuck_follows_reference_velocity() -> None:
    c = SarcController(SarcParams())
    s = c.initial()
    out = c.step(s, 0.0, 0.0, 0.0, Reference(0.0, -0.3, 0.0))
    assert out.stuck
    # r = -v = 0.3 > 0 so K_D r pushes negative too; the breakaway term adds -tau_st^.
    assert out.current <= -1.0 - 2.5 * 0.3 + 1e-9


def test_adaptation_moves_estimates_down_the_gradient() -> None:
    c = SarcController(SarcParams())
    s = c.step(c.initial(), 0.0, 0.0, 0.6, Reference(0.0, 0.5, 1.0)).state
    # q' > v, so r > 0: Phi' = -Omega1 Y r lowers J^ (v' > 0), (B+k)^ (v > 0), tau_st^ (s > 0).
    s2 = c.step(s, 0.001, 0.0, 0.6, Reference(0.0, 0.5, 1.0)).state
    assert s2.J < s.J and s2.Bk < s.Bk and s2.tau_st < s.tau_st
    assert all(b >= a for a, b in zip(s.psi, s2.psi, strict=True))


def test_breakaway_adaptation_raises_tau_st_while_stuck() -> None:
    c = SarcController(SarcParams())
    s = c.step(c.initial(), 0.0, 0.0, 0.0, Reference(0.0, 0.2, 0.0)).state
    s2 = c.step(s, 0.01, 0.0, 0.0, Reference(0.0, 0.2, 0.0)).state
    assert s2.tau_st == pytest.approx(s.tau_st + 0.01 * 10.0 * 0.2)


def test_tau_st_bounded_below_and_paper_preset_is_not() -> None:
    ref = Reference(0.0, 0.5, 0.0)
    for guards, expect_nonneg in ((Safeguards(), True), (PAPER_SAFEGUARDS, False)):
        c = SarcController(replace(SarcParams(), safeguards=guards))
        s = c.initial()
        for k in range(200):  # q' far above v: r > 0 drives tau_st^ down hard
            s = c.step(s, k * 0.001, 0.0, 3.0, ref).state
        assert (s.tau_st >= 0.0) == expect_nonneg


def test_tanh_gain_capped_and_counted_from_enable() -> None:
    p = replace(SarcParams(), initial=replace(SarcParams().initial, Psi=(1.0, 0, 0, 0)),
                safeguards=replace(Safeguards(), robust_slope_max=None))
    c = SarcController(p)
    r = 1e-4
    s = c.step(c.initial(), 1000.0, 0.0, r, Reference(0.0, 0.0, 0.0)).state
    assert s.t_enable == 1000.0  # enable time is the first step's, not t = 0
    late = c.step(s, 1100.0, 0.0, r, REF0)
    # J^ v' (v' = -lambda e'), -K_D r, and the robust term with the capped slope 60.
    expect = 1.0 * (-4.0 * r) - 2.5 * r - 1.0 * 2.5 * math.tanh(60.0 * r)
    assert late.current == pytest.approx(expect, rel=1e-6)


def test_robust_slope_capped() -> None:
    # rho^ 1, K_T 2.5, a 10: slope 25 at enable, under the cap; at 10 s a + b t = 60 gives
    # 150, so the cap (50) sets the tanh gain to 50 / 2.5 = 20.
    p = replace(SarcParams(), initial=replace(SarcParams().initial, Psi=(1.0, 0, 0, 0)))
    c = SarcController(p)
    r = 1e-4
    s = c.step(c.initial(), 0.0, 0.0, r, REF0)
    assert s.current == pytest.approx(-4.0 * r - 2.5 * r - 2.5 * math.tanh(10.0 * r), rel=1e-6)
    late = c.step(s.state, 10.0, 0.0, r, REF0)
    assert late.current == pytest.approx(-4.0 * r - 2.5 * r - 2.5 * math.tanh(20.0 * r),
                                         rel=1e-6)


@pytest.mark.parametrize("regressor, climbs", [("desired", False), ("v_dot", True)])
def test_velocity_noise_does_not_ratchet_inertia_with_the_desired_regressor(
        regressor: str, climbs: bool) -> None:
    # Zero-mean noise on q' at rest: r = n, v' = -lambda n, so -v' r = lambda n^2 > 0 always.
    g = replace(Safeguards(), J_regressor=regressor, phi_sigma=0.0, psi_deadzone=1.0)
    c = SarcController(replace(SarcParams(), safeguards=g))
    s = c.initial()
    for k in range(1000):
        n = 0.02 if k % 2 else -0.02
        s = c.step(s, k * 0.001, 0.0, n, REF0).state
    # Expected climb with v': Omega1 lambda n^2 T = 20 * 4 * 4e-4 * 1 s = 0.032.
    j_hat = s.J
    if climbs:
        assert j_hat - 1.0 == pytest.approx(0.032, rel=0.01)
    else:
        assert j_hat == pytest.approx(1.0, abs=1e-12)


def test_inertia_and_damping_projected_onto_their_bounds() -> None:
    g = replace(Safeguards(), J_max=1.2, Bk_max=26.0, phi_sigma=0.0)
    c = SarcController(replace(SarcParams(), safeguards=g))
    s = c.initial()
    for k in range(500):  # q' below v with v, v' > 0: r < 0 drives J^ and (B+k)^ up
        s = c.step(s, k * 0.001, 0.0, 0.0, Reference(0.0, 0.5, 2.0)).state
    assert s.J == 1.2 and s.Bk == 26.0


def test_phi_leakage_returns_estimates_to_their_initial_values() -> None:
    c = SarcController(replace(SarcParams(), safeguards=replace(Safeguards(), phi_sigma=0.01)))
    s = c.initial()._replace(t_enable=0.0, J=3.0, Bk=30.0, tau_st=2.0)
    for k in range(1, 1001):  # r = 0 exactly, moving: only the leakage acts
        s = c.step(s, k * 0.01, 0.0, 1.0, Reference(0.0, 1.0, 0.0)).state
    # 10 s at sigma 0.01: the offsets decay by exp(-0.1) = 0.905.
    decay = math.exp(-0.1)
    j_hat = s.J
    assert j_hat - 1.0 == pytest.approx(2.0 * decay, rel=1e-3)
    assert s.Bk - 25.0 == pytest.approx(5.0 * decay, rel=1e-3)
    assert s.tau_st - 1.0 == pytest.approx(1.0 * decay, rel=1e-3)


def test_psi_deadzone_stops_noise_ratchet() -> None:
    c = SarcController(SarcParams())
    s = c.step(c.initial(), 0.0, 0.0, 0.3, Reference(0.0, 0.29, 0.0)).state
    for k in range(1, 100):  # |r| = 0.01 < 0.04: inside the dead-zone
        s = c.step(s, k * 0.001, 0.0, 0.3, Reference(0.0, 0.29, 0.0)).state
    assert s.psi == (0.0, 0.0, 0.0, 0.0)


def test_estimates_frozen_while_saturated() -> None:
    p = replace(SarcParams(), current_limit=1.0)
    c = SarcController(p)
    s = c.step(c.initial(), 0.0, 0.5, 2.0, REF0).state
    out = c.step(s, 0.001, 0.5, 2.0, REF0)
    assert out.saturated and out.current == -1.0
    assert (out.state.J, out.state.Bk, out.state.tau_st, out.state.psi) == (
        s.J, s.Bk, s.tau_st, s.psi)


def test_pd_law_and_clamp() -> None:
    c = PDController(PDParams(kp=10.0, kd=2.5, current_limit=3.0))
    out = c.step(None, 0.0, 0.1, 0.2, Reference(0.0, 0.0, 0.0))
    assert out.current == pytest.approx(-10 * 0.1 - 2.5 * 0.2)
    assert c.step(None, 0.0, 1.0, 0.0, REF0).current == -3.0
