"""The soak's short version (bench/soak.py runs the hour): three simulated minutes of the
sampled paper scenario and of the slow trajectory with friction hysteresis."""

from __future__ import annotations

import pytest

from bench.soak import scenarios, soak_report
from sarcd.rehearsal import sim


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
    assert lo >= 0.5 and hi < 2.5
    lo, hi = r["estimate_ranges_after_minute_1"]["J_hat"]
    assert lo >= 1.9 and hi <= 2.1  # true J 2.0


def test_slow_trajectory_with_hysteresis_stays_bounded_and_tracks(
        reports: dict[str, dict]) -> None:
    # This motion hardly excites J^: with the paper's v' regressor, velocity noise drove J^
    # from 1.0 to 2.5 in two minutes (and to 161 in the hour), the current's roughness with it.
    for name in ("slow_hysteresis", "slow_hysteresis_sigma"):
        r = reports[name]
        assert r["all_finite"]
        assert r["last_over_first_settled"] <= 1.5 and r["rms_last_minute"] < 2e-3
        assert r["current_rms_diff_last_over_first_settled"] <= 1.5
        assert all(0.0 <= v <= 5.0 for v in r["estimate_ranges"]["psi2_hat"])
        settled = r["estimate_ranges_after_minute_1"]
        assert settled["J_hat"][1] - settled["J_hat"][0] < 0.1
        assert settled["Bk_hat"][1] - settled["Bk_hat"][0] < 2.0
    # Psi^ leakage keeps the robust term small where the dead-zone alone lets it grow.
    assert reports["slow_hysteresis_sigma"]["estimate_ranges"]["rho_hat"][1] < \
        0.25 * reports["slow_hysteresis"]["estimate_ranges"]["rho_hat"][1]
