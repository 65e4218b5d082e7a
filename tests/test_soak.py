"""The soak's short version (bench/soak.py runs the hour): three simulated minutes of the
sampled paper scenario and of the slow trajectory with friction hysteresis."""

from __future__ import annotations

import pytest

from bench.soak import scenarios, soak_report
from sarcd import sim


@pytest.fixture(scope="module")
def reports() -> dict[str, dict]:
    out = {}
    for name, scn in scenarios(180.0).items():
        res = sim.run(scn)
        out[name] = soak_report(res["columns"], res["period"])
    return out


def test_paper_scenario_does_not_drift(reports: dict[str, dict]) -> None:
    r = reports["paper"]
    assert r["all_finite"]
    assert r["last_over_first_settled"] <= 1.5 and r["rms_last_minute"] < 5e-4
    assert r["current_rms_diff_last_over_first_settled"] <= 1.5
    lo, hi = r["estimate_ranges"]["J_hat"]
    assert lo >= 0.9 and hi < 2.5


def test_slow_trajectory_with_hysteresis_stays_bounded_and_tracks(
        reports: dict[str, dict]) -> None:
    # What holds. What does not (J^ drifts without persistent excitation, and the current's
    # roughness with it) is measured by bench/soak.py and stated in the README.
    for name in ("slow_hysteresis", "slow_hysteresis_sigma"):
        r = reports[name]
        assert r["all_finite"]
        assert r["last_over_first_settled"] <= 1.5 and r["rms_last_minute"] < 2e-3
        assert all(0.0 <= v <= 5.0 for v in r["estimate_ranges"]["psi2"])
    # Psi^ leakage keeps the robust term small where the dead-zone alone lets it grow.
    assert reports["slow_hysteresis_sigma"]["estimate_ranges"]["rho_hat"][1] < \
        0.25 * reports["slow_hysteresis"]["estimate_ranges"]["rho_hat"][1]
