"""The plant: stick-slip switching, Stribeck curve, hysteresis, step-size independence."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from sarcd import config
from sarcd.control import trajectory
from sarcd.plant.encoder import position_from_counts
from sarcd.plant.friction import FrictionParams, Hysteresis, breakaway, residual, slipping
from sarcd.plant.motor import Motor, MotorParams
from sarcd.plant.plant import Plant, PlantParams
from sarcd.rehearsal import sim

FS = 1.5 + 0.35 * math.sin(0.5)  # breakaway level of the paper's plant (beta2 = 0)


def hold(motor: Motor, current: float, seconds: float, h: float = 5e-5) -> None:
    for _ in range(round(seconds / h)):
        motor.step(h, current)


def test_breakaway_level_includes_position_term() -> None:
    assert breakaway(FrictionParams(), 0.0) == pytest.approx(FS)
    assert pytest.approx(1.668, abs=1e-3) == FS


def test_stays_stuck_below_breakaway_and_friction_balances_current() -> None:
    m = Motor(MotorParams())
    hold(m, 0.99 * FS, 1.0)
    assert m.q == 0.0 and m.v == 0.0 and m.stuck
    assert m.friction == pytest.approx(0.99 * FS)


def test_breaks_away_just_above_breakaway() -> None:
    m = Motor(MotorParams())
    hold(m, 1.01 * FS, 0.5)
    assert m.v > 0.0 and m.q > 0.0 and not m.stuck


def test_stribeck_dip_lowers_friction_with_speed() -> None:
    p = FrictionParams()
    near_zero = slipping(p, 0.0, 1e-6)
    fast = slipping(p, 0.0, 1.0) - p.k_vis * 1.0
    assert near_zero == pytest.approx(FS, abs=1e-5)
    assert fast == pytest.approx(FS - 0.4 * (1 - math.exp(-10.0)), abs=1e-6)
    assert slipping(p, 0.0, -0.5) == pytest.approx(-slipping(p, 0.0, 0.5))


def test_hysteresis_uses_deceleration_curve() -> None:
    p = FrictionParams(hysteresis=Hysteresis(enabled=True, tau_e_decel=0.2, T0_decel=5.0))
    assert slipping(p, 0.0, 0.3, decelerating=True) == pytest.approx(
        FS - 0.2 * (1 - math.exp(-1.5)) + 7.5 * 0.3)
    assert slipping(p, 0.0, 0.3, decelerating=False) == pytest.approx(
        FS - 0.4 * (1 - math.exp(-3.0)) + 7.5 * 0.3)
    assert slipping(p, 0.0, 0.3) == slipping(p, 0.0, 0.3, decelerating=False)  # by default


def test_the_curve_switch_is_a_schmitt_trigger_on_the_peak_and_the_trough() -> None:
    """Decelerating once the speed falls a band below its peak so far, accelerating again once
    it rises a band above its trough since: a wobble inside the band keeps the curve."""
    fr = FrictionParams(hysteresis=Hysteresis(enabled=True, speed_band=0.01))
    m = Motor(MotorParams(friction=fr))
    seen = []
    for speed in (0.2, 0.5, 0.495, 0.489, 0.3, 0.305, 0.309, 0.311, 0.305, 0.302, 0.300):
        m._track_acceleration(speed)
        seen.append(m.decelerating)
    assert seen == [False, False, False, True, True, True, True, False, False, False, True]


def curve_flips(speed_band: float) -> int:
    """A 10 s sampled PD run of the paper's set-up with hysteresis: how often the plant swaps
    between its accelerating and decelerating curves while moving."""
    scn = sim.load_scenario("paper")
    fr = scn.plant.motor.friction
    fr = replace(fr, hysteresis=replace(fr.hysteresis, enabled=True, speed_band=speed_band))
    scn = replace(scn, controller="pd",
                  plant=replace(scn.plant, motor=replace(scn.plant.motor, friction=fr)))
    plant, ctrl = Plant(scn.plant), config.make_controller(scn)
    ref = trajectory.make(scn.trajectory)
    state, motor, flips = ctrl.initial(), plant.motor, 0
    for k in range(10000):
        fb, t = plant.feedback(), 1e-3 * k
        out = ctrl.step(state, t, position_from_counts(fb.counts, 16384), fb.velocity, ref(t))
        state = out.state
        for _ in range(20):
            was = motor.decelerating
            plant.advance(plant.h, out.current)
            flips += motor.v != 0.0 and motor.decelerating != was
    return flips


def test_hysteresis_curves_do_not_flip_at_low_speed() -> None:
    # 16 velocity reversals in 10 s: one switch to the decelerating curve per stroke. Switching
    # on the sign of each step's acceleration (band 0) flipped 833 times.
    assert curve_flips(0.01) <= 20
    assert curve_flips(0.0) > 200


def test_coasting_motor_stops_and_sticks_with_zero_current() -> None:
    m = Motor(MotorParams(), v0=0.5)
    hold(m, 0.0, 1.0)
    assert m.v == 0.0 and m.stuck
    assert m.q > 0.0


def test_reverses_when_current_exceeds_breakaway_the_other_way() -> None:
    m = Motor(MotorParams(), v0=0.2)
    hold(m, -3.0, 1.0)
    assert m.v < -0.01


def test_friction_dip_deeper_than_breakaway_is_rejected() -> None:
    with pytest.raises(ValueError, match="tau_e"):
        FrictionParams(tau_e=1.4)


def test_residual_matches_eq14() -> None:
    p = FrictionParams()
    v = 0.05
    expect = 0.35 * math.exp(-30 * v) - 0.4 * math.exp(-10 * v) + 0.05 - 0.35 * math.sin(0.5)
    assert residual(p, 0.35, 30.0, 0.0, v) == pytest.approx(expect)
    assert residual(p, 0.35, 30.0, 0.0, 0.0) == 0.0


def _stick_slip_run(rate_hz: float) -> tuple[float, float]:
    """Sinusoidal current that alternately sticks and slips; returns (stuck time, final q)."""
    plant = Plant(replace(PlantParams(), rate_hz=rate_hz))
    stuck = 0.0
    dt = 1e-3
    for k in range(3000):
        plant.advance(dt, 2.5 * math.sin(2 * math.pi * 1.0 * k * dt))
        stuck += dt if plant.motor.v == 0.0 else 0.0
    return stuck, plant.motor.q


def test_stick_slip_does_not_depend_on_step_size() -> None:
    s20, q20 = _stick_slip_run(20000.0)
    s40, q40 = _stick_slip_run(40000.0)
    assert s20 > 0.5  # it really sticks for a good part of each cycle
    assert s40 == pytest.approx(s20, abs=0.01)
    assert q40 == pytest.approx(q20, rel=0.01, abs=1e-4)


def test_current_limit_clamps() -> None:
    plant = Plant(replace(PlantParams(), current_limit=5.0))
    plant.advance(0.01, 100.0)
    assert plant.current == 5.0
    plant.advance(0.01, -100.0)
    assert plant.current == -5.0


def test_advance_keeps_fractional_time() -> None:
    plant = Plant(PlantParams())
    for _ in range(1000):
        plant.advance(0.00107, 0.0)  # not a multiple of the 50 us step
    assert plant.time == pytest.approx(1.07, abs=plant.h)


@pytest.mark.parametrize(("friction", "error"), [
    ({"tau_e": 1.16}, "tau_e (1.16) must not exceed tau_st - |beta1| (1.15)"),
    ({"hysteresis": {"enabled": True, "tau_e_decel": 1.3}},
     "hysteresis.tau_e_decel (1.3) must not exceed tau_st - |beta1| (1.15)"),
    ({"tau_e": 1.2, "hysteresis": {"enabled": True, "tau_e_decel": 1.3}},
     "tau_e (1.2) must not exceed tau_st - |beta1| (1.15)"),
    ({"hysteresis": {"enabled": False, "tau_e_decel": 1.3}}, None),  # not used: no reversal
    ({"tau_e": 1.15, "beta": [-0.35, 0.0, 0.5]}, None),  # the floor takes |beta1|
    ({"beta": [-1.2, 0.0, 0.5]}, "tau_e (0.4) must not exceed tau_st - |beta1| (0.3)"),
])
def test_a_stribeck_dip_below_the_lowest_breakaway_level_is_refused_by_name(
        friction: dict, error: str | None) -> None:
    """A dip deeper than tau_st - |beta1| would make friction push the motor somewhere on its
    travel: refused naming the dip (the decelerating one too, when hysteresis uses it)."""
    data = {"plant": {"motor": {"friction": friction}}}
    if error is None:
        config.from_dict(sim.Scenario, data, "t.yaml")
        return
    with pytest.raises(config.ConfigError) as err:
        config.from_dict(sim.Scenario, data, "t.yaml")
    assert str(err.value) == (f"t.yaml: plant.motor.friction: {error}: friction would reverse "
                              "sign while slipping")


def test_static_hysteresis_with_lugre_is_refused_in_the_users_words() -> None:
    data = {"plant": {"motor": {"friction": {"model": {"kind": "lugre"},
                                             "hysteresis": {"enabled": True}}}}}
    with pytest.raises(config.ConfigError) as err:
        config.from_dict(sim.Scenario, data, "t.yaml")
    assert str(err.value) == ("t.yaml: plant.motor.friction: hysteresis is the static model's: "
                              "LuGre has its own frictional lag")


# Coulomb and viscous friction alone have a closed-form solution to judge the integrator by.
COULOMB = MotorParams(J=2.0, B=10.0, friction=FrictionParams(tau_e=0.0, beta=(0.0, 0.0, 0.0)))
C_DAMP = COULOMB.B + COULOMB.friction.k_vis  # 17.5 A s/rad


def _coulomb_run(h: float, seconds: float, current: float, v0: float) -> Motor:
    m = Motor(COULOMB, v0=v0)
    hold(m, current, seconds, h)
    return m


def test_a_coasting_motor_stops_where_the_exact_solution_does_to_second_order() -> None:
    """J v' = -1.5 - 17.5 v from 0.05 rad/s stops at J v0/c - (F J/c^2) ln(1 + c v0/F), inside
    a step: the integrator finds the instant and stays there."""
    v0, j, f = 0.05, COULOMB.J, COULOMB.friction.tau_st
    exact = j * v0 / C_DAMP - f * j / C_DAMP**2 * math.log(1.0 + C_DAMP * v0 / f)
    errors = []
    for h in (1e-3, 2e-3):
        m = _coulomb_run(h, 0.5, 0.0, v0)
        assert m.v == 0.0 and m.stuck
        errors.append(m.q - exact)
    assert abs(errors[0]) < 1e-7 and 3.0 < errors[1] / errors[0] < 5.0


def test_a_reversal_inside_a_step_goes_on_the_other_way_for_the_time_left() -> None:
    """-3 A against 0.05 rad/s: it stops within 10 ms, breaks away backwards in the same step
    (3 A > the 1.5 A breakaway) and at 0.1 s is where the two exact arcs put it."""
    v0, j, i, f = 0.05, COULOMB.J, -3.0, COULOMB.friction.tau_st
    t1 = j / C_DAMP * math.log(1.0 + C_DAMP * v0 / (f - i))
    q1 = j * v0 / C_DAMP - (f - i) * j / C_DAMP**2 * math.log(1.0 + C_DAMP * v0 / (f - i))
    back = (-i - f) / C_DAMP  # the speed it tends to backwards
    decay = math.exp(-C_DAMP * (0.1 - t1) / j)
    q_exact = q1 - back * (0.1 - t1) + back * j / C_DAMP * (1.0 - decay)
    v_exact = -back * (1.0 - decay)
    errors = []
    for h in (1e-3, 2e-3):
        m = _coulomb_run(h, 0.1, i, v0)
        errors.append((m.q - q_exact, m.v - v_exact))
    assert abs(errors[0][0]) < 3e-7 and abs(errors[0][1]) < 2e-6
    assert 2.5 < errors[1][0] / errors[0][0] < 5.0 and 2.5 < errors[1][1] / errors[0][1] < 5.0


@pytest.mark.parametrize("decelerating", [False, True])
@pytest.mark.parametrize(("q", "v"), [(0.0, 0.3), (0.7, 0.3), (-1.1, -0.2), (2.0, 1.5)])
def test_the_integrators_acceleration_is_the_friction_maps(q: float, v: float,
                                                           decelerating: bool) -> None:
    """The motor's own copy of the map's arithmetic (read once for speed) against
    ``slipping``: position-dependent (beta2 != 0), Stribeck, hysteresis's other curve."""
    fr = FrictionParams(beta=(0.35, 2.0, 0.5),
                        hysteresis=Hysteresis(enabled=True, tau_e_decel=0.2, T0_decel=5.0))
    p = MotorParams(friction=fr)
    m = Motor(p, q0=q, v0=v)
    m.decelerating = decelerating
    h, i = 1e-9, 2.5
    m.step(h, i)
    expected = (i - p.B * v - slipping(fr, q, v, decelerating)) / p.J
    assert (m.v - v) / h == pytest.approx(expected, rel=1e-5)


def test_breaking_away_starts_from_the_breakaway_level_not_the_stribeck_dip() -> None:
    m = Motor(MotorParams())
    m.step(1e-9, FS + 0.5)
    assert m.v / 1e-9 == pytest.approx(0.5 / 2.0, rel=1e-5)


def test_the_step_is_second_order_where_friction_varies_along_the_travel() -> None:
    """beta2 = 20 rad^-1: friction changes within a step, so the corrector must read it where
    the predictor put the motor. Halving h quarters the error against a 1e-5 s reference."""
    p = MotorParams(friction=FrictionParams(beta=(0.35, 20.0, 0.5)))

    def run(h: float) -> float:
        m = Motor(p, v0=0.5)
        hold(m, 12.0, 0.2, h)
        return m.q

    ref = run(1e-5)
    errors = [run(h) - ref for h in (2e-3, 4e-3)]
    assert abs(errors[0]) < 1e-6 and 3.5 < errors[1] / errors[0] < 4.5
