"""Reference generators: values and derivatives agree (finite differences)."""

from __future__ import annotations

import pytest

from sarcd.control import trajectory as tr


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
        if a.a == b.a:  # not straddling one of the trapezoid's acceleration corners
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
