"""drive_emulator.faults.Injector on its own: what each setting puts in a cycle's plan, what it
counts, when a drive fault is due, and that a seed gives the same run twice. The drive node's
own tests (test_drive_injection_exact.py) take the plan from here and judge the frames."""

from __future__ import annotations

import random
from dataclasses import fields

import pytest

from drive_emulator.faults import FaultConfig, Injector, Plan

FRACTIONS = ("drop_fraction", "duplicate_fraction", "reorder_fraction", "wrong_length_fraction",
             "stale_fraction", "spike_fraction", "velocity_extreme_fraction")


def plans(inj: Injector, n: int, dt: float = 0.001) -> list[Plan]:
    return [inj.plan(k * dt) for k in range(n)]


def test_the_defaults_inject_nothing_and_say_so() -> None:
    inj = Injector(FaultConfig())
    assert not inj.active
    assert plans(inj, 100) == [Plan()] * 100
    assert inj.due_fault(1e9) is None
    assert inj.injected == {} and not inj.fault_raised


ACTIVATORS = [*[(f, 0.5) for f in FRACTIONS], ("delay_ms", 2.0), ("silent_at_s", 0.0),
              ("fault_at_s", 1.0)]
# These act only with another setting: the seed, a spike's size, a fault's kind, a silence's
# length.
MODIFIERS = {"seed", "spike_counts", "fault_kind", "silent_for_s"}


@pytest.mark.parametrize(("name", "value"), ACTIVATORS)
def test_each_setting_alone_makes_the_injector_active(name: str, value: float) -> None:
    assert Injector(FaultConfig(**{name: value})).active


def test_every_setting_is_an_activator_or_a_modifier() -> None:
    # A new injection must be added to the active check (and to ACTIVATORS).
    assert {f.name for f in fields(FaultConfig)} == {n for n, _ in ACTIVATORS} | MODIFIERS
    for name in MODIFIERS - {"fault_kind"}:
        assert not Injector(FaultConfig(**{name: 2})).active
    assert not Injector(FaultConfig(fault_kind="OverCurrent")).active


def test_a_fraction_draws_from_the_seeded_generator_and_nothing_else_does() -> None:
    # Only drop_fraction is set: the other checks must not draw, or the sequence would shift.
    inj = Injector(FaultConfig(seed=42, drop_fraction=0.3))
    rng = random.Random(42)
    want = [not rng.random() < 0.3 for _ in range(2000)]
    got = [p.send for p in plans(inj, 2000)]
    assert got == want
    assert inj.injected == {"dropped": want.count(False)}
    assert 500 < want.count(False) < 700
    again = [p.send for p in plans(Injector(FaultConfig(seed=42, drop_fraction=0.3)), 2000)]
    other = [p.send for p in plans(Injector(FaultConfig(seed=43, drop_fraction=0.3)), 2000)]
    assert again == got and other != got


def test_a_dropped_frame_is_only_dropped() -> None:
    inj = Injector(FaultConfig(drop_fraction=1.0, delay_ms=5.0, spike_fraction=1.0,
                               duplicate_fraction=1.0))
    assert plans(inj, 10) == [Plan(send=False)] * 10
    assert inj.injected == {"dropped": 10}


@pytest.mark.parametrize(("setting", "plan", "counted"), [
    ({"delay_ms": 2.5}, Plan(delay_s=0.0025), "delayed"),
    ({"wrong_length_fraction": 1.0}, Plan(wrong_length_first=True), "wrong_length"),
    ({"stale_fraction": 1.0}, Plan(stale_first=True), None),  # counted by the node, if sent
    ({"spike_fraction": 1.0, "spike_counts": -777}, Plan(spike=-777), "spike"),
    ({"velocity_extreme_fraction": 1.0}, Plan(velocity_extreme=True), "velocity_extreme"),
    ({"duplicate_fraction": 1.0}, Plan(duplicate=True), "duplicated"),
    ({"reorder_fraction": 1.0}, Plan(hold=True), "reordered"),
])
def test_each_injection_plans_and_counts_its_own(setting: dict, plan: Plan,
                                                 counted: str | None) -> None:
    inj = Injector(FaultConfig(**setting))
    assert plans(inj, 7) == [plan] * 7
    assert inj.injected == ({counted: 7} if counted else {})


def test_a_duplicated_frame_is_not_also_reordered() -> None:
    inj = Injector(FaultConfig(duplicate_fraction=1.0, reorder_fraction=1.0))
    assert plans(inj, 5) == [Plan(duplicate=True)] * 5
    assert inj.injected == {"duplicated": 5}


def test_all_at_once_each_is_planned_and_counted() -> None:
    inj = Injector(FaultConfig(delay_ms=1.0, wrong_length_fraction=1.0, stale_fraction=1.0,
                               spike_fraction=1.0, velocity_extreme_fraction=1.0,
                               reorder_fraction=1.0))
    assert plans(inj, 3) == [Plan(delay_s=0.001, wrong_length_first=True, stale_first=True,
                                  spike=100_000, velocity_extreme=True, hold=True)] * 3
    assert inj.injected == {"delayed": 3, "wrong_length": 3, "spike": 3,
                            "velocity_extreme": 3, "reordered": 3}


def test_silence_covers_its_window_from_its_start_to_before_its_end() -> None:
    inj = Injector(FaultConfig(silent_at_s=1.0, silent_for_s=0.5, drop_fraction=1.0))
    # Inside the window it is "silent", not "dropped", and draws nothing.
    assert [inj.plan(t).send for t in (1.0, 1.25, 1.4999)] == [False] * 3
    assert inj.injected == {"silent": 3}
    inj = Injector(FaultConfig(silent_at_s=1.0, silent_for_s=0.5))
    assert [inj.plan(t).send for t in (0.9999, 1.0, 1.5, 2.0)] == [True, False, True, True]
    assert inj.injected == {"silent": 1}


def test_the_drive_fault_is_due_once_from_its_time() -> None:
    inj = Injector(FaultConfig(fault_at_s=2.0, fault_kind="OverCurrent"))
    assert [inj.due_fault(t) for t in (0.0, 1.9999)] == [None, None]
    assert inj.injected == {} and not inj.fault_raised
    assert inj.due_fault(2.0) == "OverCurrent"
    assert inj.fault_raised is True
    assert [inj.due_fault(t) for t in (2.0, 3.0, 1e9)] == [None] * 3
    assert inj.injected == {"fault_OverCurrent": 1}
    late = Injector(FaultConfig(fault_at_s=2.0))
    assert late.due_fault(50.0) == "EncoderError" and late.injected == {"fault_EncoderError": 1}
