"""Encoder quantisation and the drive's velocity tracker."""

from __future__ import annotations

import math

import pytest

from sarcd.plant.encoder import EncoderParams, VelocityTracker, counts, position_from_counts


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
