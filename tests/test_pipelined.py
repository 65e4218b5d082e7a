"""The pipelined cycle (``loop.pipelined``) on simulated time (tests/simrig.py): exact frames.

Each cycle commands from the answers to the Sync the cycle before sent after its commands,
takes what has come without waiting, and holds when it woke so late that those answers were
sampled before a stall. The unpipelined cycle is run beside it where the two must differ.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import replace
from pathlib import Path

import can
import pytest

from drive_emulator.faults import FaultConfig
from sarcd import config
from sarcd.daemon import Daemon, DaemonConfig, StartupError
from sarcd.link.base import LinkError
from sarcd.link.native import NativeLink
from sarcd.plant.encoder import position_from_counts
from sarcd.schema import ConfigError
from tests.busrig import commands, off
from tests.harness import daemon_config, new_channel
from tests.simrig import LATENCY, Run, SimBus, run, sim_config
from tests.test_drive_node_exact import on_node
from tests.test_sim_safety import two_axes, two_drives

RATE = 1000.0
T = 1.0 / RATE


def pipelined(cfg: DaemonConfig, on: bool = True) -> DaemonConfig:
    return replace(cfg, loop=replace(cfg.loop, pipelined=on))


def sarcd_frames(r: Run) -> list[tuple[float, str, int]]:
    """sarcd's Syncs and commands, in order: (time, name, counter)."""
    return [(f.t, f.name, int(f.values["Counter"])) for f in r.bus.frames("sarcd")
            if f.name in ("Sync", "CurrentCommand")]


def test_each_cycle_commands_from_the_last_cycles_sync_then_sends_the_next() -> None:
    r = run(pipelined(sim_config(RATE)), duration=1.0)
    s = r.summary
    assert r.rc == 0 and s["faults"] == {} and s["missed_feedback"] == 0, s
    assert s["pipelined"] is True and s["bad_frames"] == {}
    frames = sarcd_frames(r)
    # After the start-up (disable, first Sync, its answer, first command), every deadline
    # sends the command answering the Sync sent at the deadline before, then the next Sync.
    # The last is the shutdown's zero command (checked off below), after the last Sync.
    running = [f for f in frames if f[0] >= T][:-1]
    pairs = list(zip(running[::2], running[1::2], strict=True))
    assert len(pairs) == s["cycles"] - 1
    assert off(commands(r.bus.frames("sarcd"))[-1])
    for (t_cmd, cmd, c_cmd), (t_sync, sync, c_sync) in pairs:
        assert (cmd, sync) == ("CurrentCommand", "Sync") and t_cmd == t_sync
        # The Sync sent in slot k is the next slot's (the counter is the slot, as unpipelined).
        assert c_sync == (c_cmd + 1) % 256 == (round(t_sync / T) + 1) % 256
    # ... one period after that Sync went out (the first: after the start-up cycle's wait).
    sent = [f for f in frames if f[1] == "Sync"]
    ages = []
    for (t_cmd, _, c_cmd), (t_sync, _, c_sync) in zip(running[::2], sent[1:], strict=False):
        assert c_cmd == c_sync
        ages.append(t_cmd - t_sync)
    assert ages[0] == pytest.approx(T - 2 * LATENCY)
    assert min(ages[1:]) == pytest.approx(T) and max(ages[1:]) == pytest.approx(T)
    # Its figures say so: from the request to the command, one period; unpipelined, the
    # Sync's way there and the answer's way back.
    # (1 us histogram bins: a bin's floor.)
    assert s["sample_age_us"]["p50"] == pytest.approx(1e6 * T, abs=1.0)
    assert s["sample_age_us"]["max"] == pytest.approx(1e6 * T, abs=1.0)
    same = run(sim_config(RATE), duration=1.0).summary
    assert same["pipelined"] is False
    assert same["sample_age_us"]["max"] == pytest.approx(2e6 * LATENCY, abs=1.0)


def test_the_pipelined_daemon_tracks_like_the_simulator(sarc_sampled: dict) -> None:
    r = run(pipelined(daemon_config(RATE)), duration=10.0)
    s = r.summary
    assert r.rc == 0 and s["faults"] == {} and s["missed_feedback"] == 0
    assert s["overruns"] == 0 and s["bad_frames"] == {}
    # Measured: 2.215e-4 against sarc-sim's 2.265e-4 rad over [5, 10] s. The period of
    # feedback delay costs nothing here (bench/cia402_delay.py: 0.99x with one sample).
    assert s["rms_error_half"] == pytest.approx(sarc_sampled["rms_error_half"], rel=0.05)
    for k in ("J_hat", "Bk_hat", "tau_st_hat"):
        assert s["final_estimates"][k] == pytest.approx(sarc_sampled["final_estimates"][k],
                                                        rel=0.03)


def test_an_answer_past_the_window_serves_the_pipelined_cycle_only() -> None:
    """Answers 0.9 of a period after their Sync: past the window, before the next deadline."""
    late = 0.45 * T  # each way
    piped = run(pipelined(sim_config(RATE)), duration=0.5, latency=late).summary
    assert piped["faults"] == {} and piped["missed_feedback"] == 0, piped
    # While it waited for the first answer: the first Sync's (past the window of the first
    # cycle, which then asked again) and that Sync's (it came after the second deadline).
    assert piped["bad_frames"] == {"stale_counter": 2}
    with pytest.raises(StartupError, match=r"no valid DriveFeedback from node 1 in 0\.2 s"):
        run(sim_config(RATE, startup_timeout_s=0.2), duration=0.5, latency=late)


def test_a_dropped_answer_is_one_miss_and_no_age() -> None:
    r = run(pipelined(sim_config(RATE, max_missed_feedback=25)),
            faults=FaultConfig(drop_fraction=0.05, seed=3), duration=1.0)
    s = r.summary
    dropped = r.drive.inject.injected["dropped"]
    assert r.rc == 0 and dropped >= 20 and s["missed_feedback"] == dropped
    assert s["bad_frames"] == {}  # a drop leaves nothing to judge stale
    assert r.healthy == s["cycles"] - dropped
    # Only the cycles that had their answer say how old it was.
    assert s["sample_age_us"]["count"] == s["cycles"] - dropped


def stall_once(at: float, periods: float) -> tuple[list[float], object]:
    stalled: list[float] = []

    def stall(t: float) -> float:
        if t >= at and not stalled:
            stalled.append(t)
            return periods * T
        return 0.0
    return stalled, stall


@pytest.mark.parametrize(("late", "held"), [(0.6, 0), (0.8, 1)])
def test_a_cycle_woken_past_the_window_holds_instead_of_using_old_answers(
        late: float, held: int) -> None:
    """Woken 0.6 of a period late, the answers to the Sync of the cycle before are 1.6 periods
    old, within a period and the 0.7 window: used. At 0.8 late they are not: the cycle reads
    them, uses none and holds (one miss); nothing is left to be judged stale."""
    stalled, stall = stall_once(0.3, late)
    r = run(pipelined(sim_config(RATE)), duration=0.6, stall=stall)
    s = r.summary
    assert stalled and r.rc == 0 and s["faults"] == {}
    assert s["wake_lateness_us"]["max"] == pytest.approx(late * T * 1e6, abs=1.0)
    assert s["overruns"] == 0 and s["missed_feedback"] == held and s["bad_frames"] == {}
    # The late cycle's command: the one before it repeated (held), or a new one.
    cmds = [(t, c) for t, name, c in sarcd_frames(r) if name == "CurrentCommand"]
    i = next(i for i, (t, _) in enumerate(cmds) if t > stalled[0])
    values = commands(r.bus.frames("sarcd"))
    assert (values[i]["Current"] == values[i - 1]["Current"]) == bool(held)
    assert s["cycles"] + s["skipped_slots"] == 0.6 * RATE + 1


def test_a_held_cycle_still_reads_a_drive_fault_and_trips_before_it_commands() -> None:
    """The drive faults at its tick at 0.305 s (enabled at 0.3 ms, due at 0.3048 s; between
    its heartbeats, so no DriveStatus says it first), and the cycle after it wakes past the
    window: the answer it will not use carries the fault bit."""
    stalled, stall = stall_once(0.305, 0.8)
    r = run(pipelined(sim_config(RATE)), duration=0.6, stall=stall,
            faults=FaultConfig(fault_at_s=0.3045, fault_kind="OverCurrent"))
    s = r.summary
    assert stalled and r.rc == 1 and s["faults"] == {"DriveFault": 1} and s["fault_node"] == 1
    assert s["fault_detail"] == "feedback carries the drive's fault bit"
    # The late cycle's first command is the trip's: zero current, Enable 0.
    after = [f.values for f in r.bus.frames("sarcd")
             if f.name == "CurrentCommand" and f.t > stalled[0]]
    assert after and all(off(c) for c in after), after


def test_a_stall_skips_its_slots_and_the_sync_sent_after_it_serves_the_next_cycle() -> None:
    stalled, stall = stall_once(0.3, 10)
    r = run(pipelined(sim_config(RATE)), duration=0.6, stall=stall)
    s = r.summary
    assert stalled and r.rc == 0 and s["faults"] == {}
    assert s["overruns"] == 1 and s["skipped_slots"] == 10
    # The late cycle held (its answers were a stall old); the next took the answer to the
    # Sync the late cycle sent.
    assert s["missed_feedback"] == 1 and s["bad_frames"] == {}
    syncs = [(t, c) for t, name, c in sarcd_frames(r) if name == "Sync" and t >= T]
    # One Sync a cycle: the counter jumps once, over the skipped slots, as unpipelined.
    gaps = sorted((b[1] - a[1]) % 256 for a, b in itertools.pairwise(syncs))
    assert gaps[0] == gaps[-2] == 1 and gaps[-1] == 11
    intervals = sorted(b[0] - a[0] for a, b in itertools.pairwise(syncs))
    assert intervals[0] == pytest.approx(T) and intervals[-1] == pytest.approx(11 * T)


def test_a_sync_repeating_the_last_counter_first_drops_what_answers_that_one() -> None:
    """255 slots skipped after a cycle whose answers were not all read put the last Sync's
    counter on the next: an answer to the old Sync, still queued, would pass for the new
    one's."""
    ch = new_channel()
    ours, drive = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual",
                                                                      channel=ch)
    try:
        lk = NativeLink(ours, {2: 16384}, clock=time.monotonic, send_timeout=0.0,
                        status_rate_hz=10.0, warn=lambda *a: None)

        def answer(counter: int, counts: int) -> None:
            drive.send(on_node("DriveFeedback", 2, Position=counts, Velocity=0.0,
                               Counter=counter, Enabled=1, Fault=0, EncoderError=0))
        waits: list[float | None] = []
        recv = ours.recv

        def recording(timeout: float | None = None) -> can.Message | None:
            waits.append(timeout)
            return recv(timeout=timeout)
        ours.recv = recording  # type: ignore[method-assign]
        lk.start_cycle(5)
        answer(5, 100)
        answer(5, 150)
        lk.start_cycle(5 + 256)
        assert lk.bad_frames == {"stale_counter": 2}
        assert waits == [0.0, 0.0, 0.0]  # what is queued, and never a wait for more
        assert lk.collect(time.monotonic()) == {}  # nothing left of it
        answer(5, 200)
        got = lk.collect(time.monotonic() + 1.0)
        assert got[2].q == position_from_counts(200, 16384)
        # A new counter drains nothing first: the old answer is judged when it is read.
        answer(5, 300)
        lk.start_cycle(6)
        answer(6, 400)
        got = lk.collect(time.monotonic() + 1.0)
        assert got[2].q == position_from_counts(400, 16384)
        assert lk.bad_frames == {"stale_counter": 3}
    finally:
        ours.shutdown()
        drive.shutdown()


def test_a_fault_on_axis_two_stops_both_and_sends_no_sync_after_it(
        caplog: pytest.LogCaptureFixture) -> None:
    drives = two_drives(FaultConfig(fault_at_s=0.3, fault_kind="OverCurrent"))
    with caplog.at_level(logging.ERROR, logger="sarcd"):
        r = run(pipelined(two_axes(RATE)), emulator=drives, duration=1.0)
    s = r.summary
    assert r.rc == 1 and s["faults"] == {"DriveFault": 1} and s["fault_node"] == 2
    assert s["axes"]["2"]["fault"] == "DriveFault" and s["axes"]["1"]["fault"] is None
    sarcd_sent = [(name, node, v) for name, node, v in r.bus.node_frames()
                  if name in ("Sync", "CurrentCommand")]
    first_off = next(i for i, (name, _, v) in enumerate(sarcd_sent)
                     if i > 3 and name == "CurrentCommand" and v["Enable"] == 0)
    tail = sarcd_sent[first_off:]
    # From the trip on: both axes zero current and disabled (the trip's frames, then the
    # shutdown's), and no Sync: the drives are asked for nothing more.
    assert [n for _, n, _ in tail] == [1, 2, 1, 2] and all(off(v) for _, _, v in tail)
    assert sarcd_sent[first_off - 1][0] == "Sync"  # the last cycle before it ran on
    assert [d.state for d in r.drives] == [0, 0]


def test_the_option_is_a_yaml_boolean_named_in_its_error(tmp_path: Path) -> None:
    good = tmp_path / "on.yaml"
    good.write_text("loop: {pipelined: true}\n")
    assert config.load(DaemonConfig, good).loop.pipelined is True
    assert DaemonConfig().loop.pipelined is False
    bad = tmp_path / "bad.yaml"
    bad.write_text("loop: {pipelined: 1}\n")
    with pytest.raises(ConfigError, match=r"loop\.pipelined: expected true or false, got 1"):
        config.load(DaemonConfig, bad)


@pytest.mark.parametrize("on", [False, True])
def test_a_link_error_from_the_request_trips_the_fault_and_asks_for_nothing_more(
        on: bool) -> None:
    """A link whose request reads the bus (cia402's start_cycle does) can raise there: the
    cycle trips as on a receive error, instead of the error escaping the loop."""
    def failing_request(d: Daemon, bus: SimBus) -> None:
        real = d.link.start_cycle

        def start_cycle(k: int) -> None:
            if bus.t >= 0.3:
                raise LinkError(None, "BusError", "receive failed: Network is down")
            real(k)
        d.link.start_cycle = start_cycle  # type: ignore[method-assign]

    r = run(pipelined(sim_config(RATE), on), duration=0.6, during=failing_request)
    s = r.summary
    assert r.rc == 1 and s["faults"] == {"BusError": 1} and s["state"] == "Fault"
    # From the trip on (pipelined, after that cycle's command had gone out): only the trip's
    # and the shutdown's zero commands, and no Sync.
    sent = [f for f in r.bus.frames("sarcd") if f.name in ("Sync", "CurrentCommand")]
    trip = next(i for i, f in enumerate(sent) if i > 2 and f.name == "CurrentCommand"
                and f.values["Enable"] == 0)
    assert [f.name for f in sent[trip:]] == ["CurrentCommand"] * 2
    assert all(off(f.values) for f in sent[trip:])
    assert sent[trip - 1].t < 0.3 + T and sent[trip].t >= 0.3
