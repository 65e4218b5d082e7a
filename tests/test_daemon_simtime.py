"""The daemon's whole cycle on the simulated timeline (tests/simrig.py) against sarc-sim.

Both run the same law on the same plant at 1 kHz; the daemon's path adds the bus codec, the
counter echo, the encoder counts through DriveFeedback, and 100 us of bus latency. Nothing
stalls here, so any difference is the daemon's own doing.
"""

from __future__ import annotations

import pytest

from tests import simrig
from tests.harness import daemon_config


@pytest.fixture(scope="module")
def paper_run() -> dict:
    r = simrig.run(daemon_config(1000.0), duration=10.0)
    return {**r.summary, "rc": r.rc}


def test_daemon_tracks_like_the_simulator(paper_run: dict, sarc_sampled: dict) -> None:
    s = paper_run
    assert s["rc"] == 0 and s["faults"] == {} and s["missed_feedback"] == 0
    assert s["overruns"] == 0 and s["bad_frames"] == {}
    # Measured: 2.260e-4 against sarc-sim's 2.265e-4 rad over [5, 10] s.
    assert s["rms_error_half"] == pytest.approx(sarc_sampled["rms_error_half"], rel=0.05)
    for k in ("J_hat", "Bk_hat", "tau_st_hat"):
        assert s["final_estimates"][k] == pytest.approx(sarc_sampled["final_estimates"][k],
                                                        rel=0.03)


def test_a_cycle_that_trips_records_no_row_for_a_command_it_never_sent() -> None:
    """Axis 2's drive faults mid-run (injected at 1 s). In that cycle axis 1's law had
    stepped, but the disarm's zero went out instead of its command: its row is dropped, so
    both axes' records end at the same, last sent, cycle. Before it both axes were fresh."""
    from dataclasses import replace

    from drive_emulator.config import EmulatorConfig
    from drive_emulator.faults import FaultConfig
    from sarcd.config import BusConfig
    from tests.test_axes import two_axis_config

    emu = [EmulatorConfig(bus=replace(BusConfig(), node_id=1)),
           EmulatorConfig(bus=replace(BusConfig(), node_id=2),
                          faults=FaultConfig(fault_at_s=1.0))]
    r = simrig.run(two_axis_config(1000.0), duration=2.0, emulator=emu)
    assert r.rc == 1 and r.summary["fault_node"] == 2
    one, two = (a.recorder.columns()["t"] for a in r.daemon.axes)
    assert len(one) == len(two) > 10 and one[-1] == two[-1]
    sent = [f for f in r.frames if f.name == "CurrentCommand" and f.values["Enable"]]
    assert len(sent) == 2 * len(one)  # a row for each command sent with a fresh law step
