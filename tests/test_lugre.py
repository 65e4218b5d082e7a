"""LuGre friction: the model's known behaviour, its numerics, and its configuration."""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import replace

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drive_emulator.config import EmulatorConfig
from drive_emulator.node import DriveNode
from sarcd import config
from sarcd.plant.friction import (
    FrictionModel,
    FrictionParams,
    Static,
    breakaway,
    level,
    slipping,
)
from sarcd.plant.lugre import (
    CREEP_VELOCITY,
    G_FLOOR,
    LugreParams,
    _relaxation,
    bristle,
    damping,
    step,
    sticking,
)
from sarcd.plant.motor import Motor, MotorParams
from sarcd.plant.plant import Plant
from sarcd.rehearsal import sim
from sarcd.schema import ConfigError, as_dict, build
from tests.harness import PROTO, Spy, new_channel

LUGRE = FrictionParams(model=FrictionModel("lugre", LugreParams()))
FS = breakaway(LUGRE, 0.0)  # 1.668 A: beta2 = 0, so g does not depend on position
SIGMA0 = LugreParams().sigma0
H = 5e-5


def lugre_motor(friction: FrictionParams = LUGRE, **motor: float) -> Motor:
    return Motor(MotorParams(friction=friction, **motor))


def ramp(m: Motor, start: float, end: float, seconds: float, h: float = H) -> None:
    n = round(seconds / h)
    for k in range(1, n + 1):
        m.step(h, start + (end - start) * k / n)


def test_presliding_is_elastic_of_order_f_over_sigma0_and_springs_back() -> None:
    m = lugre_motor()
    f = 0.95 * FS
    ramp(m, 0.0, f, 2.0)
    ramp(m, f, f, 3.0)  # hold: it settles, it does not break away
    loaded = m.q
    # Quasi-static LuGre: dz/dq = 1 - sigma0 z / g, so q = -(g / sigma0) ln(1 - F / g).
    assert m.z == pytest.approx(f / SIGMA0, rel=0.01)
    assert loaded == pytest.approx(-(FS / SIGMA0) * math.log(1.0 - f / FS), rel=0.05)
    assert abs(m.v) < 1e-4 and m.stuck
    assert loaded < 4.0 * f / SIGMA0  # presliding (13 encoder counts), no gross motion
    ramp(m, f, 0.0, 2.0)
    ramp(m, 0.0, 0.0, 3.0)
    # Unloading: dz/dq = 1 + sigma0 z / g, so it springs back by (g / sigma0) ln(1 + F / g).
    assert loaded - m.q == pytest.approx((FS / SIGMA0) * math.log(1.0 + f / FS), rel=0.05)
    assert abs(m.z) < 0.01 * f / SIGMA0


def breakaway_torque(rate: float, h: float = H) -> float:
    """Applied torque when the bristle lets go (its deflection peaks) under a torque ramp."""
    m = lugre_motor()
    t = peak_z = at = 0.0
    while m.q < 20.0 * FS / SIGMA0:
        t += h
        m.step(h, rate * t)
        if m.z > peak_z:
            peak_z, at = m.z, rate * t
    return at


def test_breakaway_torque_rises_with_the_rate_of_the_applied_torque() -> None:
    slow = breakaway_torque(0.1)
    rates = (1.0, 3.0, 10.0)
    forces = [breakaway_torque(r) for r in rates]
    assert slow == pytest.approx(FS, rel=0.08)  # quasi-static: the static breakaway level
    assert forces[0] < forces[1] < forces[2]
    assert forces[2] > 1.4 * forces[0]  # measured 1.20 FS at 1 A/s, 1.94 FS at 10 A/s
    assert breakaway_torque(10.0, h=1e-5) == pytest.approx(forces[2], rel=0.01)


def lag_loop_width(omega: float) -> float:
    """Friction under v = 0.05 (1.2 + sin wt): the widest gap between the accelerating and
    decelerating branches at equal velocity, over the third cycle."""
    p, z = LUGRE.model.params, 0.0
    n = 4000
    h = 2.0 * math.pi / omega / n
    vs, fs = np.empty(n), np.empty(n)
    for k in range(3 * n):
        v = 0.05 * (1.2 + math.sin(omega * k * h))
        z, f = bristle(p, level(LUGRE, 0.0, v), LUGRE.k_vis, z, v, h)
        if k >= 2 * n:
            vs[k - 2 * n], fs[k - 2 * n] = v, f
    rising = np.cos(omega * np.arange(n) * h) > 0.0
    grid = np.linspace(0.02, 0.1, 17)
    branches = []
    for side in (rising, ~rising):
        order = np.argsort(vs[side])
        branches.append(np.interp(grid, vs[side][order], fs[side][order]))
    return float(np.max(np.abs(branches[0] - branches[1])))


def test_frictional_lag_loop_widens_with_frequency() -> None:
    widths = [lag_loop_width(w) for w in (0.2, 1.0, 5.0, 25.0)]
    assert widths[0] < 0.01 * FS  # slow: the loop closes onto the static map
    # measured 0.002, 0.010, 0.036, 0.080 A
    assert all(b > 1.5 * a for a, b in itertools.pairwise(widths))
    assert widths[3] > 0.04 * FS


def stick_slip(model: FrictionModel, seconds: float = 30.0) -> tuple[float, float]:
    """A spring (k = 20 A/rad) pulled at 0.01 rad/s; returns the period and the spring force's
    peak-to-peak amplitude over the second half. B = 0 and k_vis 0.5: the Stribeck slope wins."""
    fp = FrictionParams(tau_st=1.5, k_vis=0.5, tau_e=0.4, T0=10.0, beta=(0.0, 0.0, 0.0),
                        model=model)
    m = Motor(MotorParams(J=2.0, B=0.0, friction=fp))
    k, vp = 20.0, 0.01
    starts, forces = [], []
    for j in range(round(seconds / H)):
        t = j * H
        was = m.v
        force = k * (vp * t - m.q)
        m.step(H, force)
        if t > seconds / 2:
            forces.append(force)
            if was <= 2 * vp < m.v:
                starts.append(t)
    periods = np.diff(starts)
    assert len(periods) >= 3 and np.ptp(periods) < 0.01 * periods.mean()  # periodic
    return float(periods.mean()), float(np.ptp(forces))


def test_spring_pulled_stick_slip_matches_the_static_model_and_the_estimate() -> None:
    # Stiff bristles (presliding 1.5e-5 rad against 0.03 rad of spring travel per cycle):
    # LuGre must then reproduce the exact stick-slip switching of the static model.
    period, amp = stick_slip(FrictionModel("lugre", LugreParams(sigma0=1e5, sigma1=447.0)))
    ref_period, ref_amp = stick_slip(FrictionModel("static", Static()))
    assert period == pytest.approx(ref_period, rel=0.03)  # 2.55 s against 2.58 s
    assert amp == pytest.approx(ref_amp, rel=0.05)
    # The classic estimate: stick while the spring force climbs back by the amplitude, then
    # slip for half a period of the mass on the spring.
    assert period == pytest.approx(amp / (20.0 * 0.01) + math.pi * math.sqrt(2.0 / 20.0),
                                   rel=0.15)


@pytest.mark.parametrize("v", [-2.0, -0.3, -0.02, 0.001, 0.05, 0.1, 1.0, 10.0])
def test_steady_state_friction_is_the_static_map(v: float) -> None:
    fp = replace(LUGRE, beta=(0.35, 2.0, 0.5))
    q, z, f = 0.3, 0.0, 0.0
    for _ in range(20000):
        z, f = bristle(fp.model.params, level(fp, q, abs(v)), fp.k_vis, z, v, 1e-3)
    assert f == pytest.approx(slipping(fp, q, v), rel=0.01)


@pytest.mark.parametrize("v", [0.5, -0.5])
def test_sticking_is_the_bristle_taking_the_motion_in_either_direction(v: float) -> None:
    """Sliding steadily the bristle leans with the motion at g / sigma0: not stuck. Leaning
    less than half of that, in the direction of motion or against it, it holds: stuck."""
    g = level(LUGRE, 0.0, abs(v))
    lean = math.copysign(g / SIGMA0, v)
    assert [sticking(LugreParams(), g, z, v) for z in (lean, 0.6 * lean, 0.4 * lean, -lean)] \
        == [False, False, True, True]
    assert sticking(LugreParams(), g, lean, 0.5 * CREEP_VELOCITY)  # creeping: stuck whatever z


def test_motor_at_constant_current_slides_on_the_static_map() -> None:
    m = lugre_motor()
    ramp(m, 5.0, 5.0, 3.0)
    assert m.v > 0.1 and not m.stuck
    assert m.friction == pytest.approx(slipping(LUGRE, m.q, m.v), rel=0.01)
    assert 5.0 - m.p.B * m.v == pytest.approx(m.friction, rel=0.01)  # it has stopped accelerating


def lugre_paper(rate_hz: float = 20000.0, **kw: object) -> sim.Scenario:
    scn = replace(sim.load_scenario("paper"), **kw)
    motor = replace(scn.plant.motor, friction=LUGRE)
    return replace(scn, plant=replace(scn.plant, rate_hz=rate_hz, motor=motor))


def test_plant_step_does_not_change_the_paper_run() -> None:
    """The paper's SARC run on LuGre, its current replayed into plants at 20 and 100 kHz."""
    run = sim.run(lugre_paper(duration=5.0))
    out = []
    for rate in (20000.0, 100000.0):
        plant = Plant(replace(lugre_paper(rate).plant))
        q, f = [], []
        for i in run["columns"]["i"]:
            q.append(plant.motor.q)
            f.append(plant.motor.friction)
            plant.advance(run["period"], i)
        out.append((np.array(q), np.array(f)))
    (q20, f20), (q100, f100) = out
    assert np.array_equal(q20, run["columns"]["q_true"])
    # Measured 1e-8 rad (of 0.41 travelled); a first-order step gave 1e-5, a 40th of a count.
    assert np.max(np.abs(q20 - q100)) < 1e-6
    assert np.sqrt(np.mean((f20 - f100) ** 2)) < 0.01 * np.sqrt(np.mean(f20 ** 2))
    # The steady-state at sticking is held by the bristle, not by a switch: it does stick.
    assert run["stuck_time_s"] > 0.05


def test_pd_on_lugre_sticks_and_its_error_does_not_depend_on_the_plant_step() -> None:
    runs = [sim.run(lugre_paper(rate, controller="pd", duration=5.0)) for rate in
            (20000.0, 100000.0)]
    rms = [float(np.sqrt(np.mean((r["columns"]["q"] - r["columns"]["qd"])[2500:] ** 2)))
           for r in runs]
    assert rms[1] == pytest.approx(rms[0], rel=0.01)
    assert runs[0]["stuck_time_s"] > 1.0 and runs[1]["stuck_time_s"] > 1.0


def test_stiff_bristle_and_damping_at_a_coarse_step_settle_without_ringing() -> None:
    # omega h = 1000 for the bristle (sigma0 1e8, J 1e-4) and h (B + sigma1) / J = 1e6 at 1 kHz:
    # the exact motion rises monotonically to the sliding speed. Holding the velocity at the
    # step's midpoint regardless (theta 1/2) overshot by 21 % and rang.
    lp = LugreParams(sigma0=1e8, sigma1=1e5, sigma1_velocity=None)
    fp = FrictionParams(beta=(0.0, 0.0, 0.0), model=FrictionModel("lugre", lp))
    q = v = z = 0.0
    vs = []
    for _ in range(300):
        q, v, z, _f = step(lp, lambda q, s: level(fp, q, s), 1e-4, 10.0, fp.k_vis, q, v, z,
                           5.0, 1e-3)
        vs.append(v)
    assert np.all(np.diff(vs) >= 0.0)
    assert 5.0 - 10.0 * v == pytest.approx(slipping(fp, q, v), rel=1e-3)


@settings(max_examples=60, deadline=None)
@given(
    sigma0=st.floats(1.0, 1e8), sigma1=st.floats(0.0, 1e5),
    vd=st.one_of(st.none(), st.floats(1e-3, 100.0)),
    J=st.floats(1e-4, 100.0), B=st.floats(0.0, 1e3), k_vis=st.floats(0.0, 1e3),
    tau_st=st.floats(0.0, 50.0), rate_hz=st.floats(1000.0, 1e6),
    currents=st.lists(st.floats(-40.0, 40.0), min_size=1, max_size=8),
)
def test_never_unstable_across_the_schema_ranges(
        sigma0: float, sigma1: float, vd: float | None, J: float, B: float, k_vis: float,
        tau_st: float, rate_hz: float, currents: list[float]) -> None:
    lp = LugreParams(sigma0=sigma0, sigma1=sigma1, sigma1_velocity=vd)
    fp = FrictionParams(tau_st=tau_st, k_vis=k_vis, tau_e=0.2 * tau_st,
                        beta=(0.1 * tau_st, 3.0, 0.0), model=FrictionModel("lugre", lp))
    h = 1.0 / rate_hz
    q = v = z = 0.0
    # The bristle never deflects beyond the largest steady deflection, g_max / sigma0.
    zmax = (1.1 * tau_st + G_FLOOR) / sigma0 * (1.0 + 1e-9)
    for i in currents:
        for _ in range(50):
            q, v, z, f = step(lp, lambda q, s: level(fp, q, s), J, B, k_vis, q, v, z, i, h)
            assert all(map(math.isfinite, (q, v, z, f)))
            assert abs(z) <= zmax


def test_friction_model_is_a_kind_tagged_section() -> None:
    data = {"plant": {"motor": {"friction": {"model": {"kind": "lugre", "sigma0": 500.0}}}}}
    scn = config.from_dict(sim.Scenario, data, "t.yaml")
    model = scn.plant.motor.friction.model
    assert model.kind == "lugre" and model.params == LugreParams(sigma0=500.0)
    assert config.from_dict(sim.Scenario, {}, "t.yaml").plant.motor.friction.model.kind == \
        "static"
    again = build(FrictionParams, as_dict(scn.plant.motor.friction), "again")
    assert again == scn.plant.motor.friction


@pytest.mark.parametrize(("model", "key", "reason"), [
    ({"kind": "lugre", "sigma0": 0.5}, "plant.motor.friction.model.sigma0", "at least 1.0"),
    ({"kind": "lugre", "tau_e_decel": 0.3}, "plant.motor.friction.model.tau_e_decel",
     "unknown key"),
    ({"kind": "static", "sigma0": 1.0}, "plant.motor.friction.model.sigma0", "unknown key"),
    ({"kind": "dahl"}, "plant.motor.friction.model.kind", "static, lugre"),
])
def test_bad_friction_model_names_the_key(model: dict, key: str, reason: str) -> None:
    data = {"plant": {"motor": {"friction": {"model": model}}}}
    with pytest.raises(ConfigError) as err:
        config.from_dict(sim.Scenario, data, "t.yaml")
    assert err.value.key == key and reason in err.value.reason


def test_static_hysteresis_with_lugre_is_rejected() -> None:
    data = {"plant": {"motor": {"friction": {"model": {"kind": "lugre"},
                                             "hysteresis": {"enabled": True}}}}}
    with pytest.raises(ConfigError, match="frictional lag"):
        config.from_dict(sim.Scenario, data, "t.yaml")


@pytest.mark.parametrize(("kind", "counts"), [("static", (0, 0)), ("lugre", (2, 6))])
def test_emulator_runs_either_model_and_shows_presliding(kind: str, counts: tuple) -> None:
    """1 A held below breakaway: the static model does not move; LuGre preslides ~4 counts."""
    data = {"plant": {"motor": {"friction": {"model": {"kind": kind}}}}}
    cfg = config.from_dict(EmulatorConfig, data, "emulator.yaml")
    ch = new_channel()
    bus = can.Bus(interface="virtual", channel=ch)
    spy = Spy(ch)
    try:
        node = DriveNode(bus, cfg)
        for k in range(26):  # 0.5 s, the watchdog fed every 20 ms
            fid, payload = PROTO.encode("CurrentCommand", {"Current": 1.0, "Counter": k,
                                                           "Enable": 1})
            node.handle(can.Message(arbitration_id=fid, data=payload, is_extended_id=False),
                        0.02 * k)
        fid, payload = PROTO.encode("Sync", {"Counter": 3})
        node.handle(can.Message(arbitration_id=fid, data=payload, is_extended_id=False), 0.52)
        fb = [v for n, v in spy.frames() if n == "DriveFeedback"][-1]
    finally:
        bus.shutdown()
        spy.bus.shutdown()
    assert counts[0] <= fb["Position"] <= counts[1]
    if kind == "lugre":  # quasi-static presliding under 1 A, 4.0 counts
        assert node.plant.motor.q == pytest.approx(-(FS / SIGMA0) * math.log(1.0 - 1.0 / FS),
                                                   rel=0.1)
    else:
        assert node.plant.motor.q == 0.0


@pytest.mark.parametrize("x", [0.0, 1e-6, 5e-5, 9.99e-5, 1e-4, 1e-3, 0.1, 1.0, 30.0])
def test_the_relaxation_factors_are_their_series_on_both_sides_of_the_switch(x: float) -> None:
    """exp(-x), (1 - exp(-x))/x and its (1 - phi)/x, here summed from their Taylor series
    (the terms are (-x)^k/k!, /(k+1)!, /(k+2)!). Below the switch to the closed form at
    x = 1e-4 the module's three terms are good to their first dropped one, x^3 / 6 at most;
    above it, the closed form's (1 - phi)/x cancels to 1.3e-12: both far below any friction
    figure's precision, and a wrong coefficient of x^2 shows at 1e-11 or more."""
    if x <= 1.0:
        terms = [(-x) ** k for k in range(25)]
        want = [math.fsum(t / math.factorial(k + n) for k, t in enumerate(terms))
                for n in (0, 1, 2)]
    else:
        want = [math.exp(-x), (1.0 - math.exp(-x)) / x, (1.0 - (1.0 - math.exp(-x)) / x) / x]
    rel = x**3 / 6.0 + 1e-15 if x < 1e-4 else 2e-12
    assert _relaxation(x) == pytest.approx(want, rel=rel, abs=0.0)


def test_the_bristle_damping_fades_as_a_gaussian_of_speed_over_vd() -> None:
    p = LugreParams()
    assert [damping(p, s) for s in (0.0, 0.03, 0.06)] == pytest.approx(
        [45.0, 45.0 / math.e, 45.0 * math.exp(-4.0)], rel=1e-12)
    flat = LugreParams(sigma1_velocity=None)
    assert damping(flat, 0.06) == 45.0


@pytest.mark.parametrize(("z", "v", "h"), [(0.0, 0.5, 1e-3), (1.2e-3, -0.05, 2e-3),
                                           (-4e-4, 0.002, 0.05)])
def test_the_bristle_over_a_step_is_its_ode_integrated(z: float, v: float, h: float) -> None:
    """dz/dt = v - sigma0 |v| z / g at constant v, F = sigma0 z + sigma1(|v|) dz/dt + sigma2 v:
    the closed form's end state and mean friction against 20,000 RK4 steps of the ODE."""
    p, g, sigma2 = LugreParams(), 1.3, 7.5
    a = p.sigma0 * abs(v) / g
    s1 = damping(p, abs(v))
    n = 20000
    dt = h / n
    zz, total = z, 0.0

    def dzdt(x: float) -> float:
        return v - a * x

    for _ in range(n):  # Simpson's rule on F over each RK4 step
        k1 = dzdt(zz)
        k2 = dzdt(zz + 0.5 * dt * k1)
        k3 = dzdt(zz + 0.5 * dt * k2)
        k4 = dzdt(zz + dt * k3)
        mid = zz + 0.5 * dt * (k1 + k2) / 2.0
        end = zz + dt * (k1 + 2 * k2 + 2 * k3 + k4) / 6.0
        f = [p.sigma0 * x + s1 * dzdt(x) + sigma2 * v for x in (zz, mid, end)]
        total += (f[0] + 4 * f[1] + f[2]) / 6.0
        zz = end
    b = bristle(p, g, sigma2, z, v, h)
    assert (b.z, b.friction) == pytest.approx((zz, total / n), rel=1e-7, abs=1e-12)


def test_a_lugre_step_holds_the_velocity_midway_unless_the_damping_is_stiff() -> None:
    """theta = 1/2 while h (B + c1) / J <= 2: here h = 0.1 s, a ratio near 1."""
    s = step(LugreParams(), functools.partial(level, LUGRE), 2.0, 10.0, 7.5, 0.0, 0.5, 0.0, 3.0,
             0.1)
    assert s.q / 0.1 == pytest.approx((0.5 + s.v) / 2.0, rel=1e-12)
