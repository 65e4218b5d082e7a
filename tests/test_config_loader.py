"""The one YAML reader and the schema's sections: duplicate keys, syntax errors and null
sections are refused in one line naming the file, the line or key, and what is allowed."""

from __future__ import annotations

from pathlib import Path

import pytest

from drive_emulator.config import EmulatorConfig
from sarcd import config
from sarcd.daemon import DaemonConfig
from sarcd.rehearsal import sim
from sarcd.schema import ConfigError

ROOT = Path(__file__).resolve().parent.parent


def write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "f.yaml"
    f.write_text(text)
    return f


def refusal(cls: type, f: Path) -> str:
    with pytest.raises(ConfigError) as info:
        config.load(cls, f)
    return str(info.value)


# -- duplicate keys ---------------------------------------------------------------------------
@pytest.mark.parametrize(("text", "line", "key"), [
    ("loop: {rate_hz: 100}\nloop: {rate_hz: 200}\n", 2, "loop"),
    ("loop: {rate_hz: 100, rate_hz: 200}\n", 1, "rate_hz"),
    ("loop:\n  rate_hz: 100\n  feedback_window: 0.5\n  rate_hz: 200\n", 4, "rate_hz"),
    ("axes:\n  - {node_id: 1}\n  - {node_id: 2, node_id: 3}\n", 3, "node_id"),
], ids=["sections", "flow", "block", "list-entry"])
@pytest.mark.parametrize("cls", [DaemonConfig, EmulatorConfig, sim.Scenario])
def test_a_key_given_twice_is_refused_with_its_line(tmp_path: Path, cls: type, text: str,
                                                     line: int, key: str) -> None:
    """Refused by the reader every file kind shares, before any schema looks at the keys."""
    f = write(tmp_path, text)
    assert refusal(cls, f) == f"{f}: line {line}: key '{key}' given twice"


def test_a_key_given_twice_via_the_scenario_loader(tmp_path: Path) -> None:
    f = write(tmp_path, "duration: 2\nduration: 3\n")
    with pytest.raises(ConfigError) as info:
        sim.load_scenario(str(f))
    assert str(info.value) == f"{f}: line 2: key 'duration' given twice"


def test_a_merge_key_may_still_be_overridden() -> None:
    data = config.parse_yaml("base: &b {rate_hz: 100, pipelined: true}\n"
                             "loop: {<<: *b, rate_hz: 200}\n", "f.yaml")
    assert data["loop"] == {"rate_hz": 200, "pipelined": True}


# -- YAML syntax ------------------------------------------------------------------------------
@pytest.mark.parametrize(("text", "reason"), [
    ("loop:\n  rate_hz: 100\n   bad indent: 1\n",
     "not valid YAML at line 3, column 14: mapping values are not allowed here"),
    ("a: [1, 2", "not valid YAML at line 1, column 9: expected ',' or ']', but got "
                 "'<stream end>'"),
    ("a: *nowhere\n", "not valid YAML at line 1, column 4: found undefined alias 'nowhere'"),
    ("a: !!python/object:os.system x\n", "not valid YAML at line 1, column 4: could not "
     "determine a constructor for the tag 'tag:yaml.org,2002:python/object:os.system'"),
    ("a: \x01\n", "not valid YAML: unacceptable character #x0001 at offset 3 (special "
                  "characters are not allowed)"),
], ids=["indent", "unclosed", "alias", "tag", "control-char"])
def test_a_yaml_error_is_one_line_naming_the_file(tmp_path: Path, text: str,
                                                   reason: str) -> None:
    f = write(tmp_path, text)
    msg = refusal(DaemonConfig, f)
    assert msg == f"{f}: {reason}"
    assert "\n" not in msg and "<unicode string>" not in msg


# -- null sections ----------------------------------------------------------------------------
NULL = "expected a mapping, got null (leave the key out for the defaults)"


@pytest.mark.parametrize(("cls", "text", "key"), [
    (DaemonConfig, "bus: null\n", "bus"),
    (DaemonConfig, "bus:\n", "bus"),
    (DaemonConfig, "sarc: null\n", "sarc"),
    (DaemonConfig, "sarc: {safeguards: null}\n", "sarc.safeguards"),
    (DaemonConfig, "loop: ~\n", "loop"),
    (DaemonConfig, "axes:\n  - {node_id: 1, sarc: null}\n", "axes[0].sarc"),
    (DaemonConfig, "axes:\n  - null\n", "axes[0]"),
    (DaemonConfig, "trajectory: null\n", "trajectory"),
    (EmulatorConfig, "plant: null\n", "plant"),
    (EmulatorConfig, "faults: null\n", "faults"),
    (EmulatorConfig, "profile: null\n", "profile"),
    (sim.Scenario, "plant: {motor: null}\n", "plant.motor"),
], ids=lambda v: v.__name__ if isinstance(v, type) else " | ".join(v.strip().splitlines()))
# (No newline in a test's id: a node id with one cannot be selected, by mutmut or by hand.)
def test_null_for_a_section_is_refused(tmp_path: Path, cls: type, text: str, key: str) -> None:
    f = write(tmp_path, text)
    assert refusal(cls, f) == f"{f}: {key}: {NULL}"


def test_null_stays_allowed_where_the_option_is_optional_and_an_empty_file_is_defaults(
        tmp_path: Path) -> None:
    cfg = config.load(DaemonConfig, write(tmp_path, "bus: {bitrate: null}\n"))
    assert cfg.bus.bitrate is None
    assert config.load(DaemonConfig, write(tmp_path, "")) == DaemonConfig()
    assert config.load(DaemonConfig, write(tmp_path, "# nothing set\n")) == DaemonConfig()
    assert config.load(EmulatorConfig, write(tmp_path, "")) == EmulatorConfig()


@pytest.mark.parametrize("path", sorted([*(ROOT / "config").glob("*.yaml"),
                                         *(ROOT / "tests" / "fixtures").glob("*.yaml"),
                                         *(ROOT / "tests" / "vcan").glob("*.yaml")]),
                         ids=lambda p: p.name)
def test_every_shipped_and_fixture_file_still_loads(path: Path) -> None:
    cls = EmulatorConfig if "emulator" in path.name else \
        sim.Scenario if path.name == "paper.yaml" else DaemonConfig
    config.load(cls, path)


# -- the emulator's axes ----------------------------------------------------------------------
def test_the_emulator_refuses_a_node_id_given_twice_as_sarcd_does(tmp_path: Path) -> None:
    f = write(tmp_path, "axes:\n  - {node_id: 1}\n  - {node_id: 2}\n  - {node_id: 1}\n")
    assert refusal(EmulatorConfig, f) == f"{f}: axes: node_id 1 given twice"
    assert refusal(DaemonConfig, f) == f"{f}: axes: node_id 1 given twice"
