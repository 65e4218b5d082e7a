"""Every benchmark script starts as the README runs it (`python bench/<name>.py`), from any
working directory: its imports resolve and its --help explains its figures in whole sentences.

bench/cia402_pair.py once imported `bench` without putting the tree on sys.path, and failed
before parsing its arguments when run as the README says.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from bench import junk_flood, wakeup
from sarcd.rehearsal import rig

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
    # The docstring's first paragraph, whole: its first line alone once ended mid-sentence.
    description = p.stdout.split("\n\n")[1]
    assert description.endswith("."), description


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
        # Where each process did run, as each saw it, not the arguments echoed back.
        assert r["loop_affinity"] == [r["loop_cpu"]] and r["peer_affinity"] == [r["peer_cpu"]]
        assert (r["loop_cpu"] == r["peer_cpu"]) == (name == "same_cpu"), r


def test_wakeup_leaves_the_caller_as_it_was_and_names_a_failed_peer() -> None:
    every_cpu = os.sched_getaffinity(0)
    fds = set(os.listdir("/proc/self/fd"))
    cpu = max(every_cpu)
    r = wakeup.round_trips(cpu, cpu, 20, 0.001)
    assert r["peer_affinity"] == [cpu] and r["trips"] == 20
    with pytest.raises(RuntimeError, match="the peer on CPU 4095 ended before it answered"):
        wakeup.round_trips(cpu, 4095, 20, 0.001)  # no such CPU: its affinity call fails
    assert os.sched_getaffinity(0) == every_cpu
    assert set(os.listdir("/proc/self/fd")) == fds


@pytest.mark.parametrize("opt,arg,why", [
    ("--placement", "split,beside",
     "unknown placement 'beside' (choose from none, split, shared)"),
    ("--placement", "shared,split,shared", "a placement named twice in 'shared,split,shared'"),
    ("--cycle", "pipelined,async", "unknown cycle 'async' (choose from same-cycle, pipelined)"),
    ("--cycle", "pipelined,pipelined", "a cycle named twice in 'pipelined,pipelined'")])
def test_axes_refuses_a_bad_placement_or_cycle_list(opt: str, arg: str, why: str,
                                                    tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "axes.py"), opt, arg],
                       cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert why in p.stderr, p.stderr


def test_junk_flood_without_the_tools_for_vcan_goes_on_to_udp(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A root machine without kmod (no modprobe) crashed here instead of using udp_multicast."""
    ran: list[list[str]] = []

    def missing(cmd: list[str], **_kw: object) -> None:
        ran.append(cmd)
        raise FileNotFoundError(2, "No such file or directory", cmd[0])

    monkeypatch.setattr(junk_flood.os, "geteuid", lambda: 0)
    monkeypatch.setattr(junk_flood.subprocess, "run", missing)
    junk_flood.bring_up_vcan()
    assert ran == [["modprobe", "vcan"]]  # the first step failed: nothing more tried


def test_cold_ops_times_each_operation_and_writes_its_json(tmp_path: Path) -> None:
    out = tmp_path / "cold.json"
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "cold_ops.py"), "--period",
                        "0.0002", "--samples", "60", "--json", str(out)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    ops = json.loads(out.read_text())["ops"]
    assert set(ops) == {"empty", "numpy_bin_increment", "list_bin_increment", "Histogram.add",
                        "Recorder.add"}
    assert all(f["samples"] == 12 for f in ops.values())  # 60 samples, round robin over 5
    # The timer pair is a cost, not a figure net of itself.
    assert ops["empty"]["cold_us"] > 0 and ops["empty"]["warm_us"] > 0
    bad = subprocess.run([sys.executable, str(ROOT / "bench" / "cold_ops.py"), "--samples", "3"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--samples" in bad.stderr
    off = subprocess.run([sys.executable, str(ROOT / "bench" / "cold_ops.py"), "--cpu", "999"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert off.returncode == 2 and "--cpu 999" in off.stderr


def test_axes_splits_cpu_into_fixed_and_per_axis_and_bounds_a_zero_floor() -> None:
    from bench import axes

    def row(n: int, rate: float, cpu: float, place: str = "none", **cycle: str) -> dict:
        return {"axes": n, "rate_hz": rate, "cpu_us_per_cycle": cpu, "placement": place,
                **cycle}

    cases = {"1x500": row(1, 500.0, 250.0), "2x500": row(2, 500.0, 300.0),
             "4x500": row(4, 500.0, 400.0), "1x1000": row(1, 1000.0, 190.0),
             "2x1000": row(2, 1000.0, 230.0), "4x1000": {"refused": "bus load"},
             "1x2000": row(1, 2000.0, 240.0), "2x500-split": row(2, 500.0, 330.0, "split"),
             "1x1000-pipelined": row(1, 1000.0, 170.0, cycle="pipelined"),
             "2x1000-pipelined": row(2, 1000.0, 200.0, cycle="pipelined")}
    split = axes.cpu_split(cases)
    # 2 kHz and split: one count each; the pipelined cycle is split apart from the other.
    assert set(split) == {"500 Hz none", "1000 Hz none", "1000 Hz none pipelined"}
    assert split["1000 Hz none pipelined"]["cpu_us_per_added_axis"] == pytest.approx(30.0)
    assert split["500 Hz none"]["cpu_us_per_added_axis"] == pytest.approx(50.0)
    assert split["500 Hz none"]["cpu_us_per_cycle_fixed"] == pytest.approx(200.0)
    assert split["1000 Hz none"]["cpu_us_per_added_axis"] == pytest.approx(40.0)
    assert split["1000 Hz none"]["cases"] == 2
    # A floor with late wake-ups is itself; none of 5,000 late bounds it by 3/5,000.
    assert axes.floor_bound_pct({"late_pct": 0.2, "over_period": 10, "cycles": 5000}) == 0.2
    assert axes.floor_bound_pct({"late_pct": 0.0, "over_period": 0, "cycles": 5000}) == \
        pytest.approx(0.06)


@pytest.mark.netns
@pytest.mark.skipif(not rig.can_netns(), reason="needs root and unshare for a private network "
                    "namespace")
def test_answer_time_times_the_emulator_and_the_bare_peer(tmp_path: Path) -> None:
    out = tmp_path / "answer.json"
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "answer_time.py"), "--axes", "2",
                        "--rate", "200", "--seconds", "1", "--json", str(out)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["axes"] == 2 and r["rate_hz"] == 200.0 and r["tree"] == str(ROOT)
    for who in ("emulator", "bare_peer"):
        f = r[who]
        assert f["cycles"] > 0 and f["missed"] < f["cycles"], (who, f)  # some cycles answered
        # Timed from the send (never before it), the first answer no later than the last.
        assert 0 < f["first_us"]["p50"] <= f["last_us"]["p50"] <= f["last_us"]["p99"], (who, f)
    bad = subprocess.run([sys.executable, str(ROOT / "bench" / "answer_time.py"), "--axes", "0"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--axes" in bad.stderr


def test_uml_runs_a_command_on_a_real_vcan0_and_returns_its_status(tmp_path: Path) -> None:
    uml = ROOT / "bench" / "uml.sh"
    assert subprocess.run(["sh", str(uml)], capture_output=True).returncode == 2  # usage
    if not shutil.which("linux.uml"):
        pytest.skip("user-mode-linux is not installed (apt-get install user-mode-linux)")
    p = subprocess.run(["sh", str(uml), "ip -o link show vcan0; pwd; exit 3"],
                       cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 3, p.stderr
    assert "vcan0" in p.stdout and "UP" in p.stdout, p.stdout
    assert str(ROOT) in p.stdout  # the command runs in the checkout, seen through hostfs
