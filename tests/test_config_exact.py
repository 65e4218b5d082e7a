"""sarcd.config's own rules, each read back exactly: what an ``axes:`` entry inherits, the
refusals of the top level and of a node given twice, the duplicate-key check around merge
keys, and the paper preset."""

from __future__ import annotations

from dataclasses import replace

import pytest

from drive_emulator.config import EmulatorConfig, drives_of
from sarcd import config
from sarcd.control.sarc import PAPER_SAFEGUARDS
from sarcd.daemon.settings import DaemonConfig
from sarcd.schema import ConfigError


def refusal(call, *args) -> str:
    with pytest.raises(ConfigError) as e:
        call(*args)
    return str(e.value)


def test_each_axis_takes_the_top_level_keys_it_does_not_give() -> None:
    cfg = config.from_dict(DaemonConfig, {
        "sarc": {"K_D": 7.0}, "trajectory": {"kind": "sine", "omega": 2.0},
        "axes": [{"node_id": 1}, {"node_id": 2, "sarc": {"K_D": 3.0}}]}, "sarcd.yaml")
    one, two = cfg.axes
    assert (one.sarc.K_D, two.sarc.K_D) == (7.0, 3.0)
    assert one.trajectory == two.trajectory and one.trajectory.kind == "sine"
    assert one.trajectory.params.omega == 2.0
    # The same rule for the emulator's drives.
    emu = config.from_dict(EmulatorConfig, {
        "plant": {"motor": {"J": 3.0}},
        "axes": [{"node_id": 1}, {"node_id": 2, "plant": {"motor": {"J": 5.0}}}]}, "e.yaml")
    assert [a.plant.motor.J for a in emu.axes] == [3.0, 5.0]


def test_an_axis_without_a_node_id_is_named_by_its_index() -> None:
    assert refusal(config.from_dict, DaemonConfig, {"axes": [{"node_id": 1}, {"sarc": {}}]},
                   "sarcd.yaml") == "sarcd.yaml: axes[1].node_id: required key is missing"
    # Not a list: left to the schema, which says what it expected.
    assert refusal(config.from_dict, DaemonConfig, {"axes": 3}, "sarcd.yaml") == \
        "sarcd.yaml: axes: expected a list, got 3"
    # Unchanged when there is nothing to expand.
    data = {"sarc": {"K_D": 2.0}}
    assert config.expand_axes(data, "x", ("sarc",)) is data


def test_the_top_level_must_be_a_mapping_and_empty_is_the_defaults() -> None:
    assert refusal(config.from_dict, DaemonConfig, [1, 2], "sarcd.yaml") == \
        "sarcd.yaml: expected a mapping at the top level"
    assert config.from_dict(DaemonConfig, None, "sarcd.yaml") == DaemonConfig()


def test_every_repeated_node_is_named_once() -> None:
    with pytest.raises(ValueError) as e:
        config.refuse_repeated_nodes([3, 1, 2, 3, 2, 2])
    assert str(e.value) == "axes: node_id 2, 3 given twice"
    config.refuse_repeated_nodes([1, 2, 3])


@pytest.mark.parametrize(("text", "where"), [
    ("base: &b {p: 1}\nx:\n  <<: *b\n  q: 1\n  q: 2\n", "line 5: key 'q' given twice"),
    ("base: &b {p: 1}\nx: {<<: *b, q: 1, q: 2}\n", "line 2: key 'q' given twice"),
    ("a:\n  b:\n    c: 1\n    c: 2\n", "line 4: key 'c' given twice"),
])
def test_a_key_given_twice_is_found_after_a_merge_key_and_in_nested_mappings(
        text: str, where: str) -> None:
    assert refusal(config.parse_yaml, text, "f.yaml") == f"f.yaml: {where}"


def test_a_merged_key_may_be_given_again_and_a_key_error_names_its_section() -> None:
    assert config.parse_yaml("base: &b {p: 1, q: 1}\nx: {<<: *b, q: 2}\n", "f.yaml")["x"] == \
        {"p": 1, "q": 2}
    assert refusal(config.parse_yaml, "a: [1", "f.yaml", "loop") == (
        "f.yaml: loop: not valid YAML at line 1, column 6: expected ',' or ']', but got "
        "'<stream end>'")


def test_a_file_that_cannot_be_read_says_why(tmp_path) -> None:
    missing = tmp_path / "none.yaml"
    assert refusal(config.read_yaml, missing) == f"{missing}: cannot read: No such file or " \
                                                 "directory"
    assert refusal(config.read_yaml, tmp_path) == f"{tmp_path}: cannot read: Is a directory"


def test_the_paper_preset_is_the_printed_law_with_the_stuck_band_kept() -> None:
    law = config.from_dict(config.LawConfig, {
        "preset": "paper",
        "sarc": {"safeguards": {"stuck_velocity": 0.02, "stuck_release": 0.05}}}, "s.yaml")
    paper = config.with_preset(law)
    assert paper.sarc.safeguards == replace(PAPER_SAFEGUARDS, stuck_velocity=0.02,
                                            stuck_release=0.05)
    assert paper.sarc.safeguards != law.sarc.safeguards
    assert replace(paper, sarc=law.sarc) == law  # nothing else changed
    default = config.from_dict(config.LawConfig, {}, "s.yaml")
    assert config.with_preset(default) is default


def emulator(data: dict) -> EmulatorConfig:
    return config.from_dict(EmulatorConfig, data, "e.yaml")


def test_each_emulated_drive_is_its_entry_or_the_top_level() -> None:
    cfg = emulator({"plant": {"motor": {"J": 4.0}}, "axes": [
        {"node_id": 1, "plant": {"motor": {"J": 3.0}}}, {"node_id": 2, "faults": {"seed": 9}}]})
    one, two = drives_of(cfg)
    assert (one.bus.node_id, one.plant.motor.J, one.faults.seed, one.axes) == (1, 3.0, 1, ())
    assert (two.bus.node_id, two.plant.motor.J, two.faults.seed, two.axes) == (2, 4.0, 9, ())
    # Nodes asked for by --nodes: an entry's own sections where there is one.
    picked = drives_of(cfg, (2, 7))
    assert [(d.bus.node_id, d.plant.motor.J, d.faults.seed) for d in picked] == [
        (2, 4.0, 9), (7, 4.0, 1)]
    [single] = drives_of(emulator({"bus": {"node_id": 5}, "plant": {"motor": {"J": 6.0}}}))
    assert (single.bus.node_id, single.plant.motor.J) == (5, 6.0)


@pytest.mark.parametrize(("data", "text"), [
    ({"profile": {"kind": "odrive", "plant": {"motor": {"J": 3.0}}}},
     "profile.plant: the plant is the top-level plant: section"),
    ({"profile": {"kind": "cia402"}, "drive": {"watchdog_ms": 40.0}},
     "drive: the cia402 profile does not use the native drive's drive: section (its drive's "
     "own parameters are under profile:)"),
    ({"profile": {"kind": "odrive"}, "axes": [{"node_id": 1}, {"node_id": 2,
                                                               "faults": {"seed": 3}}]},
     "axes[1].faults: the odrive profile does not use the native drive's faults: section "
     "(its drive's own parameters are under profile:)"),
    ({"bus": {"node_id": 16}}, "bus.node_id: node 16 is outside 0..15, the native profile's "
                               "node ids"),
    ({"profile": {"kind": "odrive"}, "axes": [{"node_id": 63}, {"node_id": 64}]},
     "axes[1].node_id: node 64 is outside 0..63, the odrive profile's node ids"),
])
def test_the_emulator_refusals_word_for_word(data: dict, text: str) -> None:
    assert refusal(emulator, data) == f"e.yaml: {text}"


def test_the_profiles_node_ranges_include_their_ends() -> None:
    assert emulator({"bus": {"node_id": 15}}).bus.node_id == 15
    ends = emulator({"profile": {"kind": "odrive"}, "axes": [{"node_id": 0}, {"node_id": 63}]})
    assert [a.node_id for a in ends.axes] == [0, 63]


def test_a_command_line_value_is_checked_by_the_file_s_schema() -> None:
    loop = DaemonConfig().loop
    assert config.override(loop, "--rate", rate_hz=500, pipelined=None).rate_hz == 500.0
    assert config.override(loop, "--rate") is loop
    with pytest.raises(ConfigError) as e:
        config.override(loop, "--rate", rate_hz=1)
    assert str(e.value) == "--rate: rate_hz: must be at least 10.0, got 1.0"
