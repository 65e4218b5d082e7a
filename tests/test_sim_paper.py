"""The paper's scenario end to end: what issue 2 says the simulator must show."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.conftest import run_summary


def test_pd_sticks_at_reversals(paper) -> None:
    r = run_summary(replace(paper, controller="pd", mode="continuous"))
    assert r["stuck_time_s"] > 1.0
    cols = r["columns"]
    half = cols["t"] >= 5.0
    assert np.max(np.abs(cols["q"] - cols["qd"])[half]) > 0.1
    # Flat-topped peaks: near each reference extremum the motor sits still for a while.
    assert np.count_nonzero(cols["qdot_true"][half] == 0.0) * 5e-5 > 0.5


def test_pd_sampled_sticks(pd_sampled) -> None:
    assert pd_sampled["stuck_time_s"] > 1.0
    assert pd_sampled["max_error_half"] > 0.1


def test_sarc_continuous_converges(sarc_continuous) -> None:
    r = sarc_continuous
    # Measured: 7.87e-5 rad, J^ 1.994, coverage 93.9 % (README "Measured"); the law and the
    # plant are deterministic, so the bounds are the figures with about 25 % of margin.
    assert r["rms_error_last_1s"] <= 1e-4
    assert r["final_estimates"]["J_hat"] == pytest.approx(2.0, rel=0.01)
    assert r["rho_covers_omega_fraction"] >= 0.92
    assert r["stuck_time_s"] < 0.01  # no sticking once compensated


def test_sarc_sampled_beats_pd_400_fold(sarc_sampled, pd_sampled) -> None:
    # Measured: 2.27e-4 rad against PD's 0.131 (575x), peak 24.6 A.
    assert sarc_sampled["rms_error_last_1s"] <= 3e-4
    assert pd_sampled["rms_error_last_1s"] >= 400 * sarc_sampled["rms_error_last_1s"]
    assert 22.0 < sarc_sampled["peak_current"] < 27.0  # the paper's peak is about 25


def test_result_survives_halving_the_plant_step(paper, sarc_sampled) -> None:
    fine = run_summary(replace(paper, plant=replace(paper.plant, rate_hz=40000.0)))
    # Measured: RMS 2.274e-4 -> 2.270e-4, J^ 1.997 -> 2.001, tau_st^ 1.445 -> 1.455 (0.7 %).
    assert fine["rms_error_last_1s"] == pytest.approx(sarc_sampled["rms_error_last_1s"], rel=0.05)
    for k in ("J_hat", "Bk_hat", "tau_st_hat"):
        assert fine["final_estimates"][k] == pytest.approx(
            sarc_sampled["final_estimates"][k], rel=0.015)


@pytest.mark.slow
def test_long_run_safeguards_keep_current_smooth(paper) -> None:
    r = run_summary(replace(paper, duration=120.0))
    crd = r["current_rms_diff"]
    assert crd["last_10pct"] <= 1.5 * crd["first_10pct"]
    est = r["final_estimates"]
    assert 1.5 < est["J_hat"] < 2.5 and 10 < est["Bk_hat"] < 25 and 0 <= est["tau_st_hat"] < 3
    assert max(est[f"psi{k}_hat"] for k in range(1, 5)) <= 5.0
    assert r["rms_error_last_1s"] <= 1.5e-3


@pytest.mark.slow
def test_paper_preset_drifts_into_chatter(paper) -> None:
    r = run_summary(replace(paper, duration=120.0, preset="paper"))
    crd = r["current_rms_diff"]
    assert crd["last_10pct"] > 3.0 * crd["first_10pct"]
    psi1 = r["columns"]["psi1_hat"]
    t = r["columns"]["t"]
    assert psi1[-1] > 2.0 * psi1[np.searchsorted(t, 20.0)]  # still climbing after 20 s
