"""Every benchmark script starts as the README runs it (`python bench/<name>.py`), from any
working directory: its imports resolve and its --help explains its figures.

bench/cia402_pair.py once imported `bench` without putting the tree on sys.path, and failed
before parsing its arguments when run as the README says.
"""

from __future__ import annotations

import json
import os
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


def test_wakeup_round_trips_end_and_report_each_placement(tmp_path: Path) -> None:
    # The peer reads until its pipe closes: a peer left holding the write end never ends.
    out = tmp_path / "wakeup.json"
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "wakeup.py"), "--trips", "200",
                        "--rate", "2000", "--json", str(out)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    got = json.loads(out.read_text())
    assert got == json.loads(p.stdout)
    cpus = sorted(os.sched_getaffinity(0))
    names = ["same_cpu", "two_cpus"] if len(cpus) > 1 else ["same_cpu"]
    assert [k for k in ("same_cpu", "two_cpus") if k in got] == names
    for name in names:
        r = got[name]
        assert r["trips"] == 200
        assert 0 < r["p50_us"] <= r["p90_us"] <= r["p99_us"] <= r["max_us"], r
        assert (r["loop_cpu"] == r["peer_cpu"]) == (name == "same_cpu"), r


def test_axes_refuses_an_unknown_placement_before_touching_the_bus(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "axes.py"), "--placement",
                        "split,beside"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "unknown placement 'beside' (choose from none, split, shared)" in p.stderr, p.stderr
