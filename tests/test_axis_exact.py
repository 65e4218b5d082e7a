"""One axis's feedback checks and counters, exactly (sarcd/daemon/axis.py): no bus, no clock.

``Axis.plausible`` is what stands between a corrupted frame and the law: a velocity above
``max_velocity``, or a position step longer than ``max_velocity`` could travel since the last
good sample (plus two counts of quantisation), is held like a missed feedback. These tests sit
on each boundary and one step past it.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from sarcd.control import trajectory
from sarcd.daemon.axis import ENABLE_GRACE, Axis, AxisFaultError
from sarcd.daemon.settings import AxisConfig
from sarcd.daemon.velocity_check import VelocityCheck
from sarcd.link.base import Sample

PERIOD = 1 / 250
CPR = 16384
COUNT = 2 * math.pi / CPR  # one encoder count, rad
VMAX = 200.0


def axis(max_missed: int = 5, **cfg: Any) -> tuple[Axis, list[tuple]]:
    """An axis whose following-error limit is out of the way unless given: most tests here
    judge the step test, on positions far from any reference."""
    warnings: list[tuple] = []
    given = {"counts_per_rev": CPR, "max_velocity": VMAX, "max_following_error": 1e6, **cfg}
    a = Axis(AxisConfig(**given), PERIOD, max_missed, None, lambda *args: warnings.append(args))
    return a, warnings


def at(q: float, qdot: float = 0.0) -> Sample:
    return Sample(q, qdot, 0.0, True)


def reach(steps: int) -> float:
    """How far a good sample may move in ``steps`` cycles: the axis's own bound, as specified."""
    return VMAX * steps * PERIOD + 2 * COUNT


@pytest.mark.parametrize("qdot", [VMAX, -VMAX, 0.0])
def test_a_velocity_up_to_max_velocity_is_plausible(qdot: float) -> None:
    a, _ = axis()
    assert a.plausible(0, at(0.0, qdot))


@pytest.mark.parametrize("qdot", [math.nextafter(VMAX, math.inf), -math.nextafter(VMAX, math.inf),
                                  2 * VMAX, math.inf, -math.inf])
def test_a_velocity_past_max_velocity_is_not(qdot: float) -> None:
    a, _ = axis()
    assert not a.plausible(0, at(0.0, qdot))


def test_the_first_sample_may_be_anywhere() -> None:
    a, _ = axis()
    assert a.plausible(7, at(1e6)) and a.plausible(7, at(-1e6))


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("k0,k", [(0, 1), (10, 13), (250, 251), (3, 40)])
def test_a_step_exactly_at_the_reach_passes_and_one_count_more_does_not(
        sign: float, k0: int, k: int) -> None:
    a, _ = axis()
    a.last_good = (k0, 0.0)
    assert a.plausible(k, at(sign * reach(k - k0)))
    assert not a.plausible(k, at(sign * (reach(k - k0) + COUNT)))
    assert not a.plausible(k, at(sign * (reach(k - k0) + 0.5 * COUNT)))


def test_the_reach_is_two_counts_beyond_max_velocity_travel() -> None:
    """The slack is two counts: a still motor whose reading moves by two counts is fine, by
    three it is not (a third count of slack would pass a corrupted low bit)."""
    b, _ = axis(max_velocity=1e-9)
    b.last_good = (5, 1.0)
    assert b.plausible(6, at(1.0 + 2 * COUNT)) and b.plausible(6, at(1.0 - 2 * COUNT))
    assert not b.plausible(6, at(1.0 + 3 * COUNT)) and not b.plausible(6, at(1.0 - 3 * COUNT))


def test_the_reach_follows_the_encoder_resolution() -> None:
    coarse = Axis(AxisConfig(counts_per_rev=1024, max_velocity=1e-9), PERIOD, 5, None,
                  lambda *a: None)
    coarse.last_good = (0, 0.0)
    count = 2 * math.pi / 1024
    assert coarse.plausible(1, at(2 * count)) and not coarse.plausible(1, at(2.5 * count))


def test_update_counts_every_cycle_and_holds_on_a_miss() -> None:
    a, warnings = axis()
    cur = []
    for k in range(4):
        cur.append(a.update(k, k * PERIOD, at(0.0)))
    assert all(fresh for _, fresh in cur)
    held = a.update(4, 4 * PERIOD, None)
    assert held == (cur[-1][0], False)
    assert a.cycles == 5 and a.missed_feedback == 1 and a.consecutive_missed == 1
    assert a.summary()["cycles"] == 5 and a.summary()["missed_feedback"] == 1
    assert warnings == [("missed1", "node %d: no feedback for cycle %d, holding %.3f A", 1, 4,
                         cur[-1][0])]
    a.update(5, 5 * PERIOD, at(0.0))
    assert a.consecutive_missed == 0 and a.cycles == 6 and a.summary()["cycles"] == 6


def test_an_implausible_sample_is_held_counted_and_not_taken_as_the_last_good() -> None:
    a, warnings = axis(node_id=3)
    current, _ = a.update(0, 0.0, at(0.0))
    assert a.last_good == (0, 0.0)
    assert a.update(1, PERIOD, at(5.0)) == (current, False)  # 5 rad in 4 ms: 1250 rad/s
    assert a.last_good == (0, 0.0) and a.bad_frames == {"implausible": 1}
    assert warnings[-1][0] == "implausible3" and warnings[-1][2:4] == (3, 1)
    # Judged against the last good sample, two cycles back now.
    assert a.update(2, 2 * PERIOD, at(reach(2)))[1] is True
    assert a.last_good == (2, reach(2)) and a.consecutive_bad == 0


def test_max_missed_in_a_row_trip_with_the_count_in_the_detail() -> None:
    a, _ = axis(max_missed=3)
    a.update(0, 0.0, at(0.0))
    a.update(1, PERIOD, None)
    a.update(2, 2 * PERIOD, None)
    with pytest.raises(AxisFaultError) as info:
        a.update(3, 3 * PERIOD, None)
    assert (info.value.kind, info.value.detail) == ("FeedbackLost", "3 cycles without feedback")
    b, _ = axis(max_missed=2)
    b.update(0, 0.0, at(0.0))
    b.update(1, PERIOD, at(9.0))
    with pytest.raises(AxisFaultError) as info:
        b.update(2, 2 * PERIOD, at(9.0))
    assert (info.value.kind, info.value.detail) == ("BadFeedback",
                                                    "2 implausible feedbacks in a row")



def test_misses_and_implausible_samples_taking_turns_still_trip() -> None:
    """Neither is a usable sample: only a good one resets the count, so max_missed cycles in
    a row without one trip, whatever mix they are: BadFeedback once any was implausible."""
    a, _ = axis(max_missed=5)
    a.update(0, 0.0, at(0.0))
    for k, s in enumerate([None, None, at(9.0), None], start=1):
        assert a.update(k, k * PERIOD, s)[1] is False
    assert (a.consecutive_missed, a.consecutive_bad) == (4, 1)
    with pytest.raises(AxisFaultError) as info:
        a.update(5, 5 * PERIOD, at(9.0))
    assert (info.value.kind, info.value.detail) == (
        "BadFeedback", "5 cycles without usable feedback, 2 of them implausible")
    b, _ = axis(max_missed=3)  # a good sample in between starts the count again
    b.update(0, 0.0, at(0.0))
    for k, s in enumerate([None, at(9.0), at(0.0), None, at(9.0)], start=1):
        assert b.update(k, k * PERIOD, s)[1] is (k == 3)
    assert (b.consecutive_missed, b.consecutive_bad) == (2, 1)


@pytest.mark.parametrize("fault", [("EncoderError", "drive reports an encoder error"),
                                   ("DriveFault", "feedback carries the drive's fault bit")])
def test_a_fault_bit_trips_at_once_even_on_an_implausible_sample(fault: tuple) -> None:
    """An encoder fault often comes with a garbage position: the fault is believed first,
    rather than the sample held as implausible while the last current stays on."""
    a, _ = axis(max_missed=5)
    a.update(0, 0.0, at(0.0))
    with pytest.raises(AxisFaultError) as info:
        a.update(1, PERIOD, Sample(1e6 * COUNT, 3 * VMAX, 0.0, True, fault))
    assert (info.value.kind, info.value.detail) == fault
    assert a.bad_frames == {} and a.consecutive_missed == 0

# -- the following-error limit ------------------------------------------------------------------

# A reference at exactly 0.25 rad from t = 0.7 s on: 0.25 + 0.5 and 0.25 - 0.5 are exact floats,
# so the boundary is the limit itself, not a rounding of it.
HELD = trajectory.parse({"kind": "step", "height": 0.25, "t_start": 0.5, "ramp": 0.2})
K_HELD = 200  # t = 0.8 s


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_position_at_the_limit_from_the_reference_is_followed_and_past_it_trips(
        sign: float) -> None:
    q_at = 0.25 + sign * 0.5
    q_past = 0.25 + sign * math.nextafter(0.5, math.inf)  # one float further off
    assert q_past - 0.25 == sign * math.nextafter(0.5, math.inf)
    a, _ = axis(max_following_error=0.5, trajectory=HELD)
    assert a.update(K_HELD, K_HELD * PERIOD, at(q_at))[1] is True
    a.book()
    state, current, rows = a.law_state, a.last_current, len(a.recorder)
    assert rows == 1
    with pytest.raises(AxisFaultError) as info:
        a.update(K_HELD + 1, (K_HELD + 1) * PERIOD, at(q_past))
    a.book()  # what the daemon would book: nothing was left to
    e = q_past - 0.25
    detail = f"position {q_past:.4f} rad is {e:+.4f} rad from the reference 0.2500 rad, " \
             "beyond max_following_error 0.5 rad"
    assert (info.value.kind, info.value.detail) == ("FollowingError", detail)
    # Tripped before the law: nothing computed from that position, nothing recorded.
    assert (a.law_state, a.last_current, len(a.recorder)) == (state, current, rows)
    # On an axis's first sample the detail says why it may be there: no homing.
    b, _ = axis(max_following_error=0.5, trajectory=HELD)
    with pytest.raises(AxisFaultError) as info:
        b.update(K_HELD, K_HELD * PERIOD, at(q_past))
    b.book()
    assert info.value.detail == detail + " on its first sample (sarcd does no homing: start " \
                                         "the axis within it of the reference)"
    assert b.last_current == 0.0 and len(b.recorder) == 0 and b.law_state == b.ctrl.initial()


@pytest.mark.parametrize("fault", [("EncoderError", "drive reports an encoder error"),
                                   ("DriveFault", "feedback carries the drive's fault bit")])
def test_a_drive_fault_names_itself_before_a_following_error(fault: tuple[str, str]) -> None:
    """A faulted drive's position may be garbage: its own fault is the one reported."""
    a, _ = axis(max_following_error=0.5)
    a.update(0, 0.0, at(0.0))
    with pytest.raises(AxisFaultError) as info:
        a.update(1, PERIOD, Sample(0.7, 0.0, 0.0, True, fault))
    assert (info.value.kind, info.value.detail) == fault


def test_the_limit_is_the_axis_own() -> None:
    """Per axis, and the default (1 rad) applies where none is given."""
    assert AxisConfig().max_following_error == 1.0
    a, _ = axis(max_following_error=2.0, trajectory=HELD)
    assert a.update(K_HELD, K_HELD * PERIOD, at(2.25))[1] is True
    b = Axis(AxisConfig(trajectory=HELD), PERIOD, 5, None, lambda *args: None)
    assert b.update(K_HELD, K_HELD * PERIOD, at(1.25))[1] is True
    with pytest.raises(AxisFaultError, match="FollowingError"):
        b.update(K_HELD + 1, (K_HELD + 1) * PERIOD, at(math.nextafter(1.25, math.inf)))


def test_a_stuck_offset_the_step_test_comes_to_accept_trips_following_error() -> None:
    """A 2 rad offset from cycle 1 on: out of reach at cycles 1 and 2 (0.8 and 1.6 rad at
    max_velocity), within it at cycle 3 (2.4 rad). The step test takes it there; the limit
    (1 rad from a reference near 0) stops the axis before the law acts on it."""
    a, _ = axis(max_following_error=1.0)
    held, _ = a.update(0, 0.0, at(0.0))
    a.book()
    assert a.update(1, PERIOD, at(2.0)) == (held, False)
    assert a.update(2, 2 * PERIOD, at(2.0)) == (held, False)
    assert a.plausible(3, at(2.0))  # the gap the limit closes
    with pytest.raises(AxisFaultError, match=r"FollowingError: position 2\.0000 rad"):
        a.update(3, 3 * PERIOD, at(2.0))
    assert a.bad_frames == {"implausible": 2} and a.last_current == held and len(a.recorder) == 1


# -- a fresh axis, and its summary --------------------------------------------------------------

def test_a_fresh_axis_starts_every_count_at_zero() -> None:
    """Tolerance 2: one miss, one implausible and one disabled sample are each ridden
    through, the second in a row trips; and the first miss holds 0 A (nothing commanded yet)."""
    a, _ = axis(max_missed=2)
    assert a.rho == 0.0 and a.cycles == 0 and a.missed_feedback == 0
    assert a.update(0, 0 * PERIOD, None) == (0.0, False)
    with pytest.raises(AxisFaultError, match="FeedbackLost"):
        a.update(1, 1 * PERIOD, None)
    a, _ = axis(max_missed=2)
    assert a.update(0, 0 * PERIOD, at(0.0, 2 * VMAX)) == (0.0, False)
    with pytest.raises(AxisFaultError, match="BadFeedback"):
        a.update(1, 1 * PERIOD, at(0.0, 2 * VMAX))
    a, _ = axis(max_missed=2)
    for k in range(3):  # the start-up grace
        a.update(k, k * PERIOD, Sample(0.0, 0.0, 0.0, False))
    with pytest.raises(AxisFaultError, match="DriveDisabled"):
        a.update(3, 3 * PERIOD, Sample(0.0, 0.0, 0.0, False))
    # Misses through the grace: the disabled count starts from its own zero.
    a, _ = axis(max_missed=3)
    a.update(0, 0.0, None)
    a.update(1, PERIOD, None)
    a.update(2, 2 * PERIOD, Sample(0.0, 0.0, 0.0, False))
    a.update(3, 3 * PERIOD, Sample(0.0, 0.0, 0.0, False))
    with pytest.raises(AxisFaultError, match=r"DriveDisabled.* in 3 cycles"):
        a.update(4, 4 * PERIOD, Sample(0.0, 0.0, 0.0, False))


def test_drive_disabled_names_what_the_drive_says_of_it() -> None:
    a, _ = axis(max_missed=1)
    for k in range(ENABLE_GRACE):
        a.update(k, k * PERIOD, Sample(0.0, 0.0, 0.0, False))
    with pytest.raises(AxisFaultError) as err:
        a.update(ENABLE_GRACE, ENABLE_GRACE * PERIOD,
                 Sample(0.0, 0.0, 0.0, False, None, "statusword 0x0233"))
    assert err.value.detail == ("the drive reports itself disabled (statusword 0x0233), with no "
                                "fault, in 1 cycles in a row of commanding it enabled")


@pytest.mark.parametrize("keep", [None, 7])
def test_the_record_keeps_what_it_is_told(keep: int | None) -> None:
    a = Axis(AxisConfig(), PERIOD, 5, keep, lambda *args: None)
    for k in range(12):
        a.update(k, k * PERIOD, at(0.0))
        a.book()
    assert a.recorder.maxlen == keep and len(a.recorder) == (12 if keep is None else 7)


def test_the_summary_of_an_axis_that_never_ran() -> None:
    a, _ = axis()
    assert a.summary() == {"node_id": 1, "cycles": 0, "missed_feedback": 0, "bad_frames": {},
                           "fault": None, "latency_us": a.latency.summary(),
                           "controller": "sarc"}


def test_the_summary_has_the_record_figures_and_the_counters_not_a_stuck_time() -> None:
    a, _ = axis(node_id=3)
    a.update(0, 0 * PERIOD, None)
    a.update(1, 1 * PERIOD, at(0.0, 2 * VMAX))
    for k in range(2, 40):
        a.update(k, k * PERIOD, at(0.0))  # standing still: the law sees itself stuck
        a.book()
    a.fault = "DriveFault"
    a.latency.add(120.0)
    s = a.summary()
    assert s["node_id"] == 3 and s["cycles"] == 40 and s["missed_feedback"] == 1
    assert s["bad_frames"] == {"implausible": 1} and s["fault"] == "DriveFault"
    assert s["latency_us"] == a.latency.summary() and s["latency_us"]["count"] == 1
    assert s["controller"] == "sarc" and s["samples"] == 38
    assert "stuck_time_s" not in s  # the controller's view, not the plant's: not reported
    assert set(s) >= {"rms_error_half", "final_estimates", "peak_current"}


# -- the velocity against the position's travel ------------------------------------------------
# At 250 Hz a window is 13 cycles (50 ms); a window is judged when the position travelled at
# least 100 counts (0.038 rad at 16384 counts/rev).

def moving(a: Axis, cycles: int, v: float, reported: float, miss_at: tuple[int, ...] = ()) -> int:
    """Cycles of a motion at ``v`` rad/s whose drive reports ``reported`` rad/s; the cycle the
    axis tripped in (AxisFaultError re-raised with it), else -1."""
    for k in range(cycles):
        try:
            a.update(k, k * PERIOD, None if k in miss_at else Sample(v * k * PERIOD, reported,
                                                                     0.0, True))
        except AxisFaultError as exc:
            exc.add_note(f"cycle {k}")
            raise
    return -1


@pytest.mark.parametrize("factor", [1.0, 4.9, 0.21])
def test_a_velocity_that_agrees_with_the_travel_within_5x_never_trips(factor: float) -> None:
    """Not one window bad, the first after the start included."""
    check = VelocityCheck(PERIOD, CPR)
    for k in range(400):
        assert check.add(k, 2.0 * k * PERIOD, 2.0 * factor) is None
        assert check.bad_windows == 0, k
    assert check.judged == 30


def test_the_lag_rule_judges_a_window_whose_lag_bound_is_within_the_travel() -> None:
    """Constant acceleration 10 rad/s^2 through a reversal from -0.01 rad/s: 0.013 rad of
    travel, a change of 0.52 rad/s, so 10 ms of lag could move the integral by 0.0052 rad:
    0.8 of half the travel, judged (and passed: the velocity is the true one)."""
    check = VelocityCheck(PERIOD, 2**20)
    v0, acc = -0.01, 10.0
    for k in range(14):
        t = k * PERIOD
        assert check.add(k, v0 * t + acc * t * t / 2, v0 + acc * t) is None
    assert check.judged == 1 and check.bad_windows == 0


def test_the_lag_rule_leaves_out_a_window_whose_lag_bound_passes_its_travel() -> None:
    """A window at 1 rad/s (judged), then one accelerating at 100 rad/s^2 from -1 rad/s:
    0.083 rad of travel against a change of 5.2 rad/s, whose 10 ms of lag bound 0.104 rad
    passes the travel: not judged. The change is taken from this window's own halves."""
    check = VelocityCheck(PERIOD, 2**20)
    for k in range(14):
        check.add(k, k * PERIOD, 1.0)
    q13, v0, acc = 13 * PERIOD, -1.0, 100.0
    for k in range(14, 27):
        t = (k - 13) * PERIOD
        check.add(k, q13 + v0 * t + acc * t * t / 2, v0 + acc * t)
    assert check.judged == 1


@pytest.mark.parametrize("factor", [-1.0, 1 / 270, 5.2, 0.0])
def test_a_velocity_of_the_wrong_sign_or_unit_trips_in_the_third_window(factor: float) -> None:
    a, _ = axis()
    with pytest.raises(AxisFaultError) as err:
        moving(a, 400, 2.0, 2.0 * factor)
    assert err.value.kind == "BadFeedback" and err.value.__notes__ == ["cycle 39"]
    assert "the drive's velocity disagrees with its position: over 13 cycles" in err.value.detail
    assert err.value.detail.endswith("3 adjacent windows; check the drive's velocity unit and "
                                     "sign")


def test_the_trip_names_the_integral_and_the_travel() -> None:
    a, _ = axis()
    with pytest.raises(AxisFaultError) as err:
        moving(a, 400, 2.0, -2.0)
    assert err.value.detail == ("the drive's velocity disagrees with its position: over 13 "
                                "cycles it integrates to -0.1040 rad against +0.1040 rad "
                                "travelled (x-1), 3 adjacent windows; check the drive's "
                                "velocity unit and sign")


def test_a_missed_sample_starts_the_window_and_the_count_again() -> None:
    """Windows close at cycles 13 and 26, both bad; the miss at 30 drops the one from 26 and
    ends the run of bad ones: the next starts at 31, and the third after it closes at 70."""
    a, _ = axis()
    with pytest.raises(AxisFaultError) as err:
        moving(a, 400, 2.0, -2.0, miss_at=(30,))
    assert err.value.__notes__ == ["cycle 70"]


def test_a_good_window_between_bad_ones_ends_their_run() -> None:
    """Bad, bad, good, bad, bad (the reported velocity's sign by window): three bad windows,
    but never three adjacent, so no trip."""
    check = VelocityCheck(PERIOD, CPR)
    signs = [-1, -1, 1, -1, -1] + [1] * 5
    for k in range(13 * len(signs) + 1):
        sign = signs[max(k - 1, 0) // 13]
        assert check.add(k, 2.0 * k * PERIOD, sign * 2.0) is None, k
    assert check.judged == len(signs) and check.bad_windows == 0


@pytest.mark.parametrize(("rate", "cycles"), [(1000.0, 50), (250.0, 13), (2000.0, 100),
                                             (100.0, 10)])
def test_the_window_is_50_ms_and_never_under_10_cycles(rate: float, cycles: int) -> None:
    assert VelocityCheck(1.0 / rate, CPR).window == cycles


@pytest.mark.parametrize(("v", "reported"), [(2.0, 10.0), (2.5, 0.5)])
def test_ratios_of_exactly_five_and_one_fifth_pass(v: float, reported: float) -> None:
    """At 256 Hz (a period exact in binary) with these speeds every sum is exact: the ratio is
    5 and 0.2 to the last bit, the bounds themselves, and they pass."""
    check = VelocityCheck(1 / 256, CPR)
    for k in range(13 * 20 + 1):
        assert check.add(k, v * k / 256, reported) is None, k
    assert check.judged == 20 and check.bad_windows == 0


def test_a_travel_of_exactly_the_minimum_is_judged() -> None:
    """0.01 rad (the minimum at 2**20 counts/rev) back and forth, the velocity reported with
    the other sign: the third window trips."""
    check = VelocityCheck(PERIOD, 2**20)
    ends = [0.0, 0.01, 0.0, 0.01]
    got = None
    for w in range(3):
        for i in range(1 if w else 0, 14):
            q = ends[w + 1] if i == 13 else ends[w] + (ends[w + 1] - ends[w]) * i / 13
            got = check.add(13 * w + i, q, -(ends[w + 1] - ends[w]) / (13 * PERIOD))
    assert check.judged == 3 and got is not None and "3 adjacent windows" in got


@pytest.mark.parametrize("phase", range(12))
def test_a_fast_oscillation_with_a_lagging_estimate_never_trips(phase: int) -> None:
    """A 109.7 Hz, 0.03 rad limit cycle, the velocity 2 ms late: several periods in each
    50-cycle window, so its halves average out and the lag rule alone would judge it (and
    trip, x0.14); its path, many times its travel, leaves it out."""
    period, om, amp, lag = 1e-3, 2 * math.pi * 109.7, 0.03, 0.002
    check = VelocityCheck(period, CPR)
    for k in range(2000):
        t = k * period + phase / 12 / 109.7
        q = (math.floor(amp * math.sin(om * t) / COUNT) + 0.5) * COUNT
        assert check.add(k, q, amp * om * math.cos(om * (t - lag))) is None, k


def test_a_window_that_barely_moves_is_bad_when_its_velocity_says_it_moved_5x_more() -> None:
    """0.005 rad in 13 cycles (under the 100-count minimum), the velocity 10x the true one:
    it integrates to 0.05 rad, bad; three such windows trip. The true velocity is not judged."""
    for factor, trips in ((10.0, True), (1.0, False)):
        check = VelocityCheck(PERIOD, CPR)
        got = [check.add(k, 0.005 * k / 13, factor * 0.005 / (13 * PERIOD)) for k in range(40)]
        assert (got[39] is not None) == trips and got[:39] == [None] * 39
        assert check.judged == (3 if trips else 0)  # the true one integrates to too little


def test_a_non_finite_sample_is_implausible() -> None:
    a, _ = axis()
    assert a.update(0, 0.0, at(0.0, math.nan)) == (0.0, False)
    assert a.update(1, PERIOD, Sample(math.nan, 0.0, 0.0, True)) == (0.0, False)
    assert a.bad_frames["implausible"] == 2


def test_a_window_not_judged_between_bad_ones_ends_their_run() -> None:
    """Bad, bad, standing still (too little travel to judge), bad, bad: no trip."""
    check = VelocityCheck(PERIOD, CPR)
    speeds = [2.0, 2.0, 0.0, 2.0, 2.0]
    q = 0.0
    for k in range(13 * len(speeds) + 1):
        v = speeds[max(k - 1, 0) // 13]
        q += v * PERIOD if k else 0.0
        assert check.add(k, q, -v) is None, k
    assert check.judged == 4 and check.bad_windows == 2


def test_a_lagging_velocity_estimate_through_reversals_never_trips() -> None:
    """A drive whose velocity lags its position by 2 ms (a tracking loop, a filter) on a
    10.1 Hz, 0.3 rad oscillation, at 12 phases: a window holding a reversal integrates to far
    less than its small travel (ratio under 0.2, in three windows running at this frequency),
    and is not judged, since its velocity changes by much more than its travel over 10 ms of
    lag."""
    period, om, amp, lag = 1e-3, 2 * math.pi * 10.1, 0.3, 0.002
    judged = 0
    for phase in range(12):
        check = VelocityCheck(period, CPR)
        for k in range(3000):
            t = k * period + phase / 12 / 10.1
            q = (math.floor(amp * math.sin(om * t) / COUNT) + 0.5) * COUNT
            assert check.add(k, q, amp * om * math.cos(om * (t - lag))) is None, (phase, k)
        judged += check.judged
    assert judged >= 12  # the windows at speed are judged, and pass


def test_a_window_that_travels_less_than_100_counts_is_not_judged() -> None:
    a, _ = axis()
    moving(a, 400, 0.7, -0.7)  # 0.036 rad a window
    assert a.velocity_check.judged == 0
    a, _ = axis()
    with pytest.raises(AxisFaultError):
        moving(a, 400, 0.8, -0.8)  # 0.042 rad


def test_the_record_row_waits_for_book_and_is_written_once() -> None:
    """The row and the period's figures come after the cycle's commands (Daemon.cycle calls
    book() once they are out); a cycle without a fresh update books nothing."""
    a, _ = axis()
    current, fresh = a.update(0, 0.0, at(0.01))
    assert fresh and len(a.recorder) == 0 and a.period_figures._n == 0
    a.book()
    a.book()
    assert len(a.recorder) == 1 and a.period_figures._n == 1
    assert a.period_figures.take()["CurrentPeak"] == abs(current) > 0.0
    assert a.recorder.columns()["i"][0] == current and a.recorder.columns()["q"][0] == 0.01
    a.update(1, PERIOD, None)  # a miss: held, nothing to book
    a.book()
    assert len(a.recorder) == 1
    a.update(2, 2 * PERIOD, at(0.01))
    a.book(sent=False)  # the cycle tripped: its command never went out
    a.book()
    assert len(a.recorder) == 1 and a.period_figures._n == 0
