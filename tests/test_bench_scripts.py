"""Every benchmark script starts as the README runs it (`python bench/<name>.py`), from any
working directory: its imports resolve and its --help explains its figures.

bench/cia402_pair.py once imported `bench` without putting the tree on sys.path, and failed
before parsing its arguments when run as the README says.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = sorted(p for p in (ROOT / "bench").glob("*.py") if "__main__" in p.read_text())


def test_every_script_is_found() -> None:
    names = {p.name for p in SCRIPTS}
    assert {"axes.py", "cia402_pair.py", "cycle_cost.py", "sleep_baseline.py"} <= names, names


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_script_help_runs_from_outside_the_tree(script: Path, tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, str(script), "--help"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("usage: " + script.name), p.stdout[:200]
