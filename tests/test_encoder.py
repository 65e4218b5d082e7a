"""Encoder quantisation, the drive's INT32 position register and its extension across the
roll-over, and the drive's velocity tracker."""

from __future__ import annotations

import math

import pytest

from sarcd.plant.encoder import (
    CountUnwrap,
    EncoderParams,
    VelocityTracker,
    counts,
    position_from_counts,
    wrap_int32,
)


def test_counts_quantise_and_centre_round_trips() -> None:
    p = EncoderParams(counts_per_rev=16384)
    res = 2 * math.pi / 16384
    assert counts(p, 0.0) == 0
    assert counts(p, -1e-9) == -1
    assert counts(p, 2 * math.pi) == 16384
    q = 0.123456
    assert abs(position_from_counts(counts(p, q), 16384) - q) <= res / 2


def _track(accel: float, v0: float, seconds: float, bw: float = 200.0) -> tuple[float, float]:
    p = EncoderParams(counts_per_rev=16384, velocity_bandwidth=bw)
    tr = VelocityTracker(p, pos0=position_from_counts(0, 16384))
    h = 5e-5
    t = 0.0
    for _ in range(int(seconds / h)):
        t += h
        q = v0 * t + 0.5 * accel * t * t
        tr.update(counts(p, q), h)
    return tr.vel, v0 + accel * t


def test_tracks_constant_velocity() -> None:
    est, true = _track(0.0, 1.0, 0.5)
    assert est == pytest.approx(true, abs=0.01)


def test_no_lag_under_constant_acceleration() -> None:
    # A type-2 loop would lag by 2 a / w = 0.1 rad/s here; the type-3 loop does not.
    est, true = _track(10.0, 0.0, 0.5)
    assert abs(est - true) < 0.02


def test_the_int32_register_rolls_over_at_its_limits() -> None:
    top, bottom = 2**31 - 1, -2**31
    assert [wrap_int32(n) for n in (0, top, top + 1, top + 2, bottom, bottom - 1)] == \
        [0, top, bottom, bottom + 1, bottom, top]
    assert wrap_int32(5 * 2**32 + 7) == 7 and wrap_int32(-3 * 2**32 - 7) == -7


def test_the_count_is_extended_across_the_roll_over_both_ways() -> None:
    top, bottom = 2**31 - 1, -2**31
    for true in ([top - 2, top, top + 1, top + 5000, top + 1, top - 3, top + 3 + 2**30],
                 [bottom + 1, bottom, bottom - 1, bottom - 2**30, bottom - 2**31 + 1],
                 [5, 5 - 2**30, 5, 5 + 2**30]):  # the largest steps taken as motion
        u = CountUnwrap()
        # Each reading is the register's; what comes out is the count the axis really made.
        assert [u(wrap_int32(n)) for n in true] == true


def test_the_first_reading_is_taken_as_it_is() -> None:
    u = CountUnwrap()
    assert u(2**31 - 1) == 2**31 - 1  # not moved towards zero
    v = CountUnwrap()
    assert v(-2**31) == -2**31


def test_a_garbage_reading_does_not_move_the_next_true_one() -> None:
    u = CountUnwrap()
    assert u(2**31 - 10) == 2**31 - 10
    assert u(2**31 - 10 - 12345) == 2**31 - 10 - 12345  # a spike, taken as it reads
    assert u(wrap_int32(2**31 + 10)) == 2**31 + 10  # the true one after it, across the wrap


def test_a_half_span_glitch_is_no_motion_and_no_new_reference() -> None:
    """Bit 31 flipped in one reading: 2^31 counts off. Taken as the new reference, it would put
    every later reading a whole span (2^32 counts) off, and the axis would trip on them."""
    for base, later in ((0, 1), (1000, 1005), (-7, -9)):
        u = CountUnwrap()
        assert u(base) == base
        glitch = u(wrap_int32(base + 2**31))  # the same as flipping bit 31
        assert abs(glitch - base) >= 2**31 - 1  # returned as read: the axis refuses it
        assert u(later) == later and u(later + 3) == later + 3
    u = CountUnwrap()
    assert u(0) == 0
    assert u(2**30 + 1) == 2**30 + 1  # over a quarter span: no motion, no reference
    assert u(5) == 5
    assert u(2**30) == 2**30  # a quarter span is still a step
    assert u(2**30 + 7) == 2**30 + 7
    v = CountUnwrap()
    assert v(0) == 0 and v(2**30) == 2**30  # exactly a quarter span: the new reference,
    # which the next reading, past the register's end, is told by
    assert v(wrap_int32(2**31 + 10)) == 2**31 + 10
