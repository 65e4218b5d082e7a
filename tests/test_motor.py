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
