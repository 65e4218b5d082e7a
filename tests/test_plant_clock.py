"""The emulator's plant clock: real time under the held current, a bounded catch-up after a
stall (drive_emulator/plant_clock.py), in every profile."""

from __future__ import annotations

import logging
from collections import Counter

import can
import pytest

from drive_emulator.cia402 import Cia402Drive
from drive_emulator.config import EmulatorConfig
from drive_emulator.node import DriveNode
from drive_emulator.odrive import ODriveAxis
from drive_emulator.plant_clock import MAX_CATCH_UP_S, PlantClock
from sarcd.plant.plant import Plant, PlantParams
from tests.odrive_harness import odrive_config


def fresh_plant() -> Plant:
    return Plant(PlantParams())


def test_it_integrates_each_gap_under_the_held_current() -> None:
    ref, plant = fresh_plant(), fresh_plant()
    clock = PlantClock(plant, Counter())
    clock.advance_to(5.0, lambda: 9.0)  # the first call only sets the clock
    assert plant.time == 0.0
    for t in (5.01, 5.03, 5.03, 5.06):
        clock.advance_to(t, lambda: 9.0)
    ref.advance(0.06, 9.0)
    assert plant.time == pytest.approx(ref.time, abs=1e-12)
    assert plant.motor.q == pytest.approx(ref.motor.q, rel=1e-9)
    assert clock.dropped_s == 0.0 and clock.counts == Counter()


def test_a_gap_at_the_bound_is_integrated_whole() -> None:
    plant = fresh_plant()
    clock = PlantClock(plant, Counter())
    clock.advance_to(0.0, lambda: 0.0)
    clock.advance_to(MAX_CATCH_UP_S, lambda: 9.0)
    assert plant.time == pytest.approx(MAX_CATCH_UP_S, abs=plant.h)
    assert clock.counts["plant_gap_dropped"] == 0


def test_a_longer_gap_is_capped_counted_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    plant, counts = fresh_plant(), Counter()
    clock = PlantClock(plant, counts, max_catch_up=0.05)
    clock.advance_to(1.0, lambda: 0.0)
    with caplog.at_level(logging.WARNING, logger="drive-emulator"):
        clock.advance_to(1.75, lambda: 9.0)
        clock.advance_to(2.0, lambda: 9.0)  # 0.25 s: 0.2 s more dropped
        clock.advance_to(2.01, lambda: 9.0)  # a normal gap after it: integrated whole
    assert plant.time == pytest.approx(0.05 + 0.05 + 0.01, abs=plant.h)
    assert counts["plant_gap_dropped"] == 2
    assert clock.dropped_s == pytest.approx(0.70 + 0.20, abs=1e-12)
    assert clock.t == 2.01
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "plant 0.750 s behind the clock (the process was starved): 0.700 s of " \
                       "it dropped, 0.700 s in all"
    assert len(lines) == 2 and lines[1].endswith("0.200 s of it dropped, 0.900 s in all")


def test_time_that_does_not_move_forwards_does_nothing() -> None:
    plant = fresh_plant()
    clock = PlantClock(plant, Counter())
    clock.advance_to(1.0, lambda: 9.0)
    clock.advance_to(1.0, lambda: 9.0)
    clock.advance_to(0.5, lambda: 9.0)
    assert plant.time == 0.0 and clock.t == 1.0


def test_the_native_drive_reports_a_dropped_gap_in_its_frame_counts() -> None:
    bus = can.Bus(interface="virtual", channel="plant-clock-test")
    try:
        node = DriveNode(bus, EmulatorConfig(), clock=lambda: 0.0)
        node.tick(0.0)
        node.tick(0.01)
        node.tick(0.01 + MAX_CATCH_UP_S + 0.5)
        assert node.counts["plant_gap_dropped"] == 1
        assert node.plant.time == pytest.approx(0.01 + MAX_CATCH_UP_S, abs=node.plant.h)
    finally:
        bus.shutdown()


def test_the_cia402_and_odrive_drives_cap_a_stall_the_same_way() -> None:
    ch = "plant-clock-profiles"
    bus = can.Bus(interface="virtual", channel=ch)
    try:
        drives = [Cia402Drive(bus, 1, None, clock=lambda: 0.0),
                  ODriveAxis(bus, 4, odrive_config(), clock=lambda: 0.0)]
        for drive in drives:
            drive.tick(0.0)
            drive.tick(0.02)
            drive.tick(0.02 + MAX_CATCH_UP_S + 1.0)
            assert drive.counts["plant_gap_dropped"] == 1, type(drive).__name__
            assert drive.plant.time == pytest.approx(0.02 + MAX_CATCH_UP_S, abs=drive.plant.h)
    finally:
        bus.shutdown()


@pytest.mark.parametrize("step", [30e-6, 60e-6, 190e-6, 1e-3, 0.02])
def test_a_drive_controller_runs_on_its_own_grid_however_the_calls_fall(step: float) -> None:
    """ODrive's velocity loop at 8 kHz: one output per 125 us of plant time, held between,
    whether the emulator is called every 30 us or every 20 ms."""
    clock = PlantClock(Plant(PlantParams()), Counter())
    outputs: list[float] = []

    def controller() -> float:
        outputs.append(clock.plant.time)
        return 1.0

    clock.advance_to(0.0, controller, 125e-6)
    t = 0.0
    while t < 0.1 - 1e-9:
        t = min(0.1, t + step)
        clock.advance_to(t, controller, 125e-6)
    assert len(outputs) == 800  # 0.1 s / 125 us, the last boundary at 0.1 s not yet crossed
    assert clock.plant.current == 1.0
