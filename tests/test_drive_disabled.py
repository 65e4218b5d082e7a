"""A drive that reports itself disabled, with no fault, while sarcd commands it enabled.

A real drive does this when its own enable input or safe torque off drops, or another tool
switched it off: it stops acting on the commands and says so only in its feedback's Enabled
bit. The loop is then open; the law would go on adapting to a motor that does not move. sarcd
treats it as it treats lost feedback: `max_missed_feedback` such samples in a row trip
DriveDisabled (ControllerStatus code DriveFault), zero current and Enable 0. On the simulated
timeline (tests/simrig.py), so every count is exact.
"""

from __future__ import annotations

import logging

import pytest

from sarcd.daemon.axis import ENABLE_GRACE
from sarcd.frames.states import ControllerFault, ControllerState
from tests.busrig import commands, from_last_sync, off
from tests.simrig import SimBus, run, sim_config

RATE = 250.0
T = 1.0 / RATE


def drive_off_between(t_off: float, t_on: float | None):
    """``during`` hook: from t_off (until t_on) the drive treats every command as Enable 0,
    as a drive whose own enable input dropped: no fault, the watchdog still fed."""

    def hook(_daemon, bus: SimBus) -> None:
        node = bus.node
        real = node.on_command

        def on_command(values: dict[str, float], now: float) -> None:
            off_now = now >= t_off and (t_on is None or now < t_on)
            real({**values, "Enable": 0} if off_now else values, now)

        node.on_command = on_command

    return hook


def feedback_enabled(r) -> list[int]:
    """The Enabled bit of every DriveFeedback on the bus, in order."""
    return [int(f.values["Enabled"]) for f in r.frames if f.name == "DriveFeedback"]


@pytest.mark.parametrize("max_missed", [1, 5, 12])
def test_a_drive_that_stays_disabled_trips_drive_disabled(
        max_missed: int, caplog: pytest.LogCaptureFixture) -> None:
    cfg = sim_config(RATE, max_missed_feedback=max_missed)
    with caplog.at_level(logging.ERROR, logger="sarcd"):
        r = run(cfg, duration=2.0, during=drive_off_between(1.0, None))
    assert [rec.getMessage() for rec in caplog.records] == [
        f"fault DriveDisabled: the drive reports itself disabled, with no fault, in "
        f"{max_missed} cycles in a row of commanding it enabled; commanding zero current and "
        "disabling every drive"]
    s = r.summary
    assert r.rc == 1 and s["state"] == "Fault" and s["faults"] == {"DriveDisabled": 1}
    assert s["axes"]["1"]["fault"] == "DriveDisabled"
    # It tripped on the max_missed-th disabled sample after the drive went off, not before.
    en = feedback_enabled(r)
    first_off = next(i for i in range(10, len(en)) if en[i] == 0)
    assert en[first_off:] == [0] * (len(en) - first_off)
    assert len(en) - first_off == max_missed
    # It tripped in the cycle of that sample (feedback i is cycle i + 1's, counting from 1).
    assert s["cycles"] == first_off + max_missed
    # From the trip on every command is zero current and Enable 0; before it Enable 1.
    tail = from_last_sync(r.frames)
    assert tail and all(off(c) for c in tail)
    before = commands(r.frames)[:-len(tail)]
    assert off(before[0]) and all(c["Enable"] == 1 for c in before[1:])
    status = [f.values for f in r.frames if f.name == "ControllerStatus"]
    assert status[-1]["State"] == ControllerState.Fault
    assert status[-1]["FaultCode"] == ControllerFault.DriveFault


def test_disabled_for_fewer_samples_than_the_tolerance_is_ridden_through() -> None:
    """Off for 3 cycles' commands with a tolerance of 5: no trip, the run ends well."""
    cfg = sim_config(RATE, max_missed_feedback=5)
    r = run(cfg, duration=2.0, during=drive_off_between(1.0, 1.0 + 2.5 * T))
    assert r.rc == 0 and r.summary["faults"] == {}
    en = feedback_enabled(r)
    assert en[5:].count(0) == 3  # three disabled samples, then enabled again
    assert r.summary["cycles"] == run(cfg, duration=2.0).summary["cycles"]  # ran to the end


def test_the_start_up_samples_before_the_first_enable_are_not_counted() -> None:
    """The drive is disabled until sarcd's first Enable 1 reaches it: with the tightest
    tolerance a healthy start must still run."""
    r = run(sim_config(RATE, max_missed_feedback=1), duration=1.0)
    assert r.rc == 0 and r.summary["faults"] == {}
    assert feedback_enabled(r)[:1] == [0]  # the drive did start disabled


def test_the_tolerance_is_exact() -> None:
    """Tolerance 3: two disabled samples in a row are ridden through, three trip."""
    cfg = sim_config(RATE, max_missed_feedback=3)
    r = run(cfg, duration=2.0, during=drive_off_between(1.0, 1.0 + 1.5 * T))
    assert r.rc == 0 and r.summary["faults"] == {}
    assert feedback_enabled(r)[5:].count(0) == 2
    r = run(cfg, duration=2.0, during=drive_off_between(1.0, 1.0 + 2.5 * T))
    assert r.rc == 1 and r.summary["faults"] == {"DriveDisabled": 1}
    assert feedback_enabled(r)[5:].count(0) == 3


@pytest.mark.parametrize("max_missed", [1, 4])
def test_a_drive_that_never_enables_trips_right_after_the_grace(max_missed: int) -> None:
    """The first ENABLE_GRACE (2) cycles' samples predate any Enable 1 the drive could show;
    the next max_missed disabled ones trip."""
    r = run(sim_config(RATE, max_missed_feedback=max_missed), duration=1.0,
            during=drive_off_between(0.0, None))
    assert r.rc == 1 and r.summary["faults"] == {"DriveDisabled": 1}
    assert r.summary["cycles"] == ENABLE_GRACE + max_missed == 2 + max_missed
    assert set(feedback_enabled(r)) == {0}
