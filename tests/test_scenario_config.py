"""Scenario files: every class of bad input is named with file, key and reason."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from sarcd import config
from sarcd.control import trajectory
from sarcd.rehearsal import sim
from sarcd.schema import ConfigError


def load_text(tmp_path: Path, text: str) -> sim.Scenario:
    f = tmp_path / "s.yaml"
    f.write_text(text)
    return sim.load_scenario(str(f))


def test_shipped_paper_scenario_matches_table_one() -> None:
    scn = sim.load_scenario("paper")
    m = scn.plant.motor
    assert (m.J, m.B, m.friction.tau_st, m.friction.k_vis, m.friction.tau_e, m.friction.T0) == (
        2.0, 10.0, 1.5, 7.5, 0.4, 10.0)
    ini = scn.sarc.initial
    assert (ini.J, ini.B_plus_kvis, ini.tau_st, scn.sarc.tau_e_hat, scn.sarc.T0_hat) == (
        1.0, 25.0, 1.0, 0.35, 30.0)
    assert m.friction.beta == (0.35, 0.0, 0.5)


@pytest.mark.parametrize(("text", "key", "reason"), [
    ("sarc: {K_T: 0.5}", "sarc.K_T", "greater than 1"),
    ("sarc: {lamda: 4}", "sarc.lamda", "unknown key"),
    ("plant: {motor: {J: fast}}", "plant.motor.J", "expected a number"),
    ("sarc: {Omega1: [1, 2]}", "sarc.Omega1", "expected 3 values"),
    ("mode: realtime", "mode", "must be one of"),
    ("trajectory: {kind: cosine, height: 1}", "trajectory.height", "unknown key"),
    ("trajectory: {kind: spiral}", "trajectory.kind", "must be one of"),
    ("plant: {motor: {friction: {tau_e: 1.9}}}", "plant.motor.friction", "tau_e"),
    ("sarc: {safeguards: {freeze_on_saturation: 1}}", "freeze_on_saturation", "true or false"),
    ("sarc: {safeguards: {J_min: 3.0, J_max: 2.0}}", "sarc.safeguards", "J_max must be"),
    ("sarc: {safeguards: {J_regressor: measured}}", "J_regressor", "must be one of"),
    ("duration: .nan", "duration", "finite"),
])
def test_bad_values_are_named(tmp_path: Path, text: str, key: str, reason: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_text(tmp_path, text)
    msg = str(info.value)
    assert str(tmp_path / "s.yaml") in msg and key in msg and reason in msg


def test_missing_file_and_bad_yaml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        sim.load_scenario(str(tmp_path / "nope.yaml"))
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_text(tmp_path, "a: [1, 2")
    with pytest.raises(ConfigError, match="mapping"):
        load_text(tmp_path, "- 1\n- 2\n")


def test_partial_file_takes_defaults(tmp_path: Path) -> None:
    scn = load_text(tmp_path, "duration: 2.5\ntrajectory: {kind: step, height: 0.3}\n")
    assert scn.duration == 2.5 and scn.sarc.lam == 4.0
    ref = trajectory.make(scn.trajectory)
    assert ref(10.0).q == pytest.approx(0.3)


def test_shipped_configs_are_their_schema_defaults() -> None:
    """config/*.yaml are the annotated defaults: each loads through its schema to exactly the
    defaults in code (one source of truth), and the VM variant differs only where it says."""
    from drive_emulator.config import EmulatorConfig
    from sarcd.daemon import DaemonConfig

    shipped = sorted(p.name for p in sim.CONFIG_DIR.glob("*.yaml"))
    assert shipped == ["emulator.yaml", "paper.yaml", "sarcd-vm.yaml", "sarcd.yaml"]
    assert config.load(DaemonConfig, sim.CONFIG_DIR / "sarcd.yaml") == DaemonConfig()
    assert config.load(EmulatorConfig, sim.CONFIG_DIR / "emulator.yaml") == EmulatorConfig()
    assert config.load(sim.Scenario, sim.CONFIG_DIR / "paper.yaml") == sim.Scenario()
    vm = config.load(DaemonConfig, sim.CONFIG_DIR / "sarcd-vm.yaml")
    assert vm.loop.max_missed_feedback == 100
    assert replace(vm, loop=replace(vm.loop, max_missed_feedback=5)) == DaemonConfig()
