"""Shared fixtures: the paper's scenario and its runs, computed once per session."""

from __future__ import annotations

import logging
from dataclasses import replace

import pytest

from sarcd.rehearsal import sim
from sarcd.results.metrics import summary
from tests.cia402_bench import bench  # noqa: F401  (one emulated CiA 402 drive on a test's clock)
from tests.cia402_rig import make_rig  # noqa: F401  (the cia402 link tests' rig)
from tests.odrive_harness import clocked  # noqa: F401  (one emulated ODrive on a test's clock)


@pytest.fixture(autouse=True)
def _root_logging_restored():
    """A CLI's main() run in-process points the root logger at the test's captured stderr;
    later tests would log into that closed stream ("I/O operation on closed file")."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.fixture(scope="session")
def paper() -> sim.Scenario:
    return sim.load_scenario("paper")


def run_summary(scn: sim.Scenario) -> dict:
    res = sim.run(scn)
    out = summary(res["columns"], res["period"])
    out["columns"] = res["columns"]
    return out


@pytest.fixture(scope="session")
def sarc_sampled(paper: sim.Scenario) -> dict:
    return run_summary(paper)


@pytest.fixture(scope="session")
def pd_sampled(paper: sim.Scenario) -> dict:
    return run_summary(replace(paper, controller="pd"))


@pytest.fixture(scope="session")
def sarc_continuous(paper: sim.Scenario) -> dict:
    return run_summary(replace(paper, mode="continuous"))
