"""sarc-sim as a user runs it: JSON keys, CSV record, figures, exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sarcd.cli import sim as cli
from sarcd.results.record import read_csv


def test_json_record_and_plots(tmp_path: Path) -> None:
    js, rec, figs = tmp_path / "r.json", tmp_path / "r.csv", tmp_path / "figs"
    rc = cli.main(["--duration", "2", "--json", str(js), "--record", str(rec),
                   "--plot", str(figs), "--quiet"])
    assert rc == 0
    r = json.loads(js.read_text())
    for key in ("rms_error_all", "max_error_all", "rms_error_half", "max_error_half",
                "rms_error_last_1s", "max_error_last_1s", "stuck_time_s", "final_estimates",
                "rho_covers_omega_fraction", "current_rms_diff", "peak_current", "wall_time_s"):
        assert key in r, key
    assert set(r["final_estimates"]) == {"J_hat", "Bk_hat", "tau_st_hat", "psi1_hat",
                                         "psi2_hat", "psi3_hat", "psi4_hat"}
    cols = read_csv(rec)
    assert len(cols["t"]) == 2001 and cols["t"][-1] == pytest.approx(2.0)
    assert cols["J_hat"][-1] == pytest.approx(r["final_estimates"]["J_hat"], rel=1e-6)
    names = {p.name for p in figs.glob("*.png")}
    assert {"fig03_pd_sticking.png", "fig04_position.png", "fig08_friction_torque.png",
            "fig09_adaptation.png", "fig10_rho_vs_omega.png", "tracking_error_log.png"} <= names
    assert all((figs / n).stat().st_size > 10_000 for n in names)


def test_json_to_stdout(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--controller", "pd", "--duration", "1", "--json", "-"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["controller"] == "pd" and r["final_estimates"] == {}


def test_bad_scenario_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("sarc: {K_D: -1}\n")
    assert cli.main(["--scenario", str(f)]) == 2
    assert "sarc.K_D" in capsys.readouterr().err


def test_usage_errors_exit_2() -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["--mode", "bogus"])
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        cli.main(["--version"])
    assert info.value.code == 0


def test_record_reader_names_bad_line(tmp_path: Path) -> None:
    f = tmp_path / "x.csv"
    f.write_text("t,qd,q,qdot,i\n0,0,0,0,0\n1,2,x,4,5\n")
    with pytest.raises(ValueError, match=r"x.csv:3"):
        read_csv(f)


def test_lugre_run_reports_its_model_and_plots_friction_against_velocity(
        tmp_path: Path) -> None:
    js, figs = tmp_path / "r.json", tmp_path / "figs"
    assert cli.main(["--friction", "lugre", "--controller", "pd", "--duration", "2", "--json",
                     str(js), "--plot", str(figs), "--quiet"]) == 0
    r = json.loads(js.read_text())
    # The motor creeps while it sticks, yet the plant's own test counts it stuck.
    assert r["friction_model"] == "lugre" and r["stuck_time_s"] > 0.3
    assert (figs / "fig11_friction_velocity.png").stat().st_size > 10_000
    assert cli.main(["--duration", "0.5", "--plot", str(tmp_path / "static"), "--quiet"]) == 0
    assert not (tmp_path / "static" / "fig11_friction_velocity.png").exists()
