"""Reference generators: values and derivatives agree (finite differences), and each kind's
values are its closed form."""

from __future__ import annotations

import math

import pytest

from sarcd.control import trajectory as tr
from sarcd.schema import ConfigError


def spec(kind: str, **kw: object) -> tr.TrajectorySpec:
    return tr.parse({"kind": kind, **kw})


@pytest.mark.parametrize("s", [
    tr.PAPER,
    spec("sine", amplitude=0.5, omega=2.0, offset=0.1),
    spec("step", height=0.2, t_start=0.1, ramp=0.4),
    spec("trapezoid", distance=-1.0, v_max=1.0, a_max=4.0, t_start=0.1, dwell=0.2, repeat=True),
    spec("trapezoid", distance=0.05, v_max=1.0, a_max=4.0),  # triangular: never cruises
])
def test_derivatives_consistent(s: tr.TrajectorySpec) -> None:
    ref = tr.make(s)
    h = 1e-6
    for k in range(1, 400):
        t = k * 0.0123
        a, b = ref(t - h), ref(t + h)
        assert (b.q - a.q) / (2 * h) == pytest.approx(ref(t).v, abs=2e-4)
        if abs(b.a - a.a) < 1.0:  # not straddling a trapezoid's corner (a jump of a_max)
            assert (b.v - a.v) / (2 * h) == pytest.approx(ref(t).a, abs=5e-3)


def test_paper_reference_values() -> None:
    ref = tr.make(tr.PAPER)
    assert ref(0.0) == (pytest.approx(0.0), pytest.approx(0.0), pytest.approx(-5.0))
    assert ref(0.2 * 3.14159265 * 2 / 2).q == pytest.approx(-0.4, abs=1e-6)


def test_trapezoid_reaches_distance_and_returns() -> None:
    s = spec("trapezoid", distance=1.0, v_max=1.0, a_max=4.0, t_start=0.0, dwell=0.5,
             repeat=True)
    ref = tr.make(s)
    move = 2 * 0.25 + 0.75  # accel 0.25 s, cruise 0.75 s
    assert ref(move + 0.25).q == pytest.approx(1.0)
    assert ref(2 * (move + 0.5) - 0.25).q == pytest.approx(0.0, abs=1e-9)
    assert max(abs(ref(k * 0.01).v) for k in range(300)) == pytest.approx(1.0)


def at(s: tr.TrajectorySpec, t: float) -> tuple[float, float, float]:
    r = tr.make(s)(t)
    return r.q, r.v, r.a


@pytest.mark.parametrize("t", [0.0, 0.137, 1.0, 2.9, 10.0])
def test_the_harmonics_are_their_closed_forms(t: float) -> None:
    a, w, off = 0.3, 2.5, -0.1
    assert at(spec("cosine", amplitude=a, omega=w, offset=off), t) == pytest.approx(
        (a * math.cos(w * t) + off, -a * w * math.sin(w * t), -a * w * w * math.cos(w * t)),
        rel=1e-12, abs=1e-15)
    assert at(spec("sine", amplitude=a, omega=w, offset=off), t) == pytest.approx(
        (a * math.sin(w * t) + off, a * w * math.cos(w * t), -a * w * w * math.sin(w * t)),
        rel=1e-12, abs=1e-15)


def test_the_step_is_the_quintic_between_rest_and_rest() -> None:
    h, t0, T = 0.3, 0.5, 0.4
    s = spec("step", height=h, t_start=t0, ramp=T)
    assert at(s, 0.0) == at(s, 0.49) == at(s, t0) == (0.0, 0.0, 0.0)
    assert at(s, t0 + T) == at(s, t0 + 1.5 * T) == at(s, 3.0) == (h, 0.0, 0.0)
    for x in (0.1, 0.25, 0.5, 0.8):
        assert at(s, t0 + x * T) == pytest.approx((
            h * (10 * x**3 - 15 * x**4 + 6 * x**5),
            h * (30 * x**2 - 60 * x**3 + 30 * x**4) / T,
            h * (60 * x - 180 * x**2 + 120 * x**3) / T**2), rel=1e-12, abs=1e-12)


def test_the_trapezoid_phases_are_their_closed_forms() -> None:
    # 1 rad at 1 rad/s and 4 rad/s^2 from t = 0.2: 0.25 s up, 0.75 s cruise, 0.25 s down.
    s = spec("trapezoid", distance=-1.0, v_max=1.0, a_max=4.0, t_start=0.2, dwell=0.5)
    assert at(s, 0.0) == at(s, 0.2) == (0.0, 0.0, 0.0)
    assert at(s, 0.3) == pytest.approx((-0.02, -0.4, -4.0))
    assert at(s, 0.7) == pytest.approx((-0.375, -1.0, 0.0))
    assert at(s, 1.3) == pytest.approx((-0.955, -0.6, 4.0))
    # Not repeating: it stays there, past any dwell.
    assert at(s, 1.45) == at(s, 2.5) == at(s, 100.0) == (-1.0, 0.0, 0.0)


def test_a_short_trapezoid_is_a_triangle() -> None:
    # 0.05 rad never reaches 1 rad/s at 4 rad/s^2: the peak is sqrt(d a) at half way.
    s = spec("trapezoid", distance=0.05, v_max=1.0, a_max=4.0, t_start=0.0)
    ta = math.sqrt(0.05 / 4.0)
    assert at(s, 0.5 * ta) == pytest.approx((0.5 * 4.0 * (0.5 * ta) ** 2, 2.0 * ta, 4.0))
    assert at(s, ta)[:2] == pytest.approx((0.025, math.sqrt(0.05 * 4.0)))  # the peak
    assert at(s, 1.5 * ta) == pytest.approx((0.05 - 0.5 * 4.0 * (0.5 * ta) ** 2,
                                             4.0 * 0.5 * ta, -4.0))
    assert at(s, 2 * ta + 1e-9) == pytest.approx((0.05, 0.0, 0.0))


def test_a_trapezoid_of_no_distance_stands_still() -> None:
    s = spec("trapezoid", distance=0.0, repeat=True, dwell=0.1)
    assert {at(s, k * 0.05) for k in range(100)} == {(0.0, 0.0, 0.0)}


def test_repeating_legs_alternate_out_and_back() -> None:
    # A leg of 2 ta = 0.2236 s and a dwell of 0.2 s: every 0.4236 s the direction turns.
    s = spec("trapezoid", distance=0.05, v_max=1.0, a_max=4.0, t_start=0.1, dwell=0.2,
             repeat=True)
    ta = math.sqrt(0.05 / 4.0)
    half = 2 * ta + 0.2
    for k in range(6):
        q, v, a = at(s, 0.1 + k * half + 0.5 * ta)
        out = k % 2 == 0
        assert q == pytest.approx(0.0125 * 0.5 if out else 0.05 - 0.0125 * 0.5)
        assert (v > 0, a > 0) == (out, out)
        assert at(s, 0.1 + k * half + 2 * ta + 0.1)[0] == pytest.approx(0.05 if out else 0.0)


def test_a_bad_section_is_named_by_its_source_and_key() -> None:
    with pytest.raises(ConfigError) as e:
        tr.parse({"kind": "bogus"})
    assert str(e.value) == ("<config>: trajectory.kind: must be one of cosine, sine, step, "
                            "trapezoid; got 'bogus'")
    with pytest.raises(ConfigError) as e:
        tr.parse({"kind": "step", "ramp": 0.0}, "axis.yaml", "axes[1].trajectory")
    assert str(e.value) == "axis.yaml: axes[1].trajectory.ramp: must be greater than 0.0, got 0.0"
