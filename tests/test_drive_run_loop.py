"""The emulator's run loop on a scripted bus and clock: it runs its plant ahead of the next Sync
(so that the answer waits on at most a quarter of a period of plant steps), wakes for a delayed
frame and for its watchdog's poll, handles everything queued before the watchdog looks, and
stops after its duration."""

from __future__ import annotations

import math
from dataclasses import replace

import can
import pytest

from drive_emulator.bank import DriveBank
from drive_emulator.config import EmulatorConfig
from drive_emulator.node import ENABLED, MAX_SYNC_INTERVAL_S, PRE_ADVANCE_AT, DriveNode
from sarcd.config import BusConfig
from tests.harness import PROTO
from tests.test_drive_node_exact import wired

PERIOD = 0.001
H = 1 / 20_000  # the plant's step at its default rate


def sync(counter: int) -> can.Message:
    fid, data = PROTO.encode("Sync", {"Counter": counter})
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def test_the_wake_is_placed_in_the_last_sync_interval_and_only_once() -> None:
    node, _wire = wired()
    assert node.pre_advance_at(0.0) is None  # no Sync yet
    node.handle(sync(0), 1.000)
    assert node.pre_advance_at(1.0001) is None  # one Sync: no interval to go by
    node.handle(sync(1), 1.001)
    assert node.pre_advance_at(1.0011) == pytest.approx(1.001 + PRE_ADVANCE_AT * PERIOD)
    assert node.pre_advance_at(1.001 + PRE_ADVANCE_AT * PERIOD) is None  # due now: past
    node.handle(sync(2), 1.001 + 2 * MAX_SYNC_INTERVAL_S)  # after a long gap: not anticipated
    assert node.pre_advance_at(1.001 + 2 * MAX_SYNC_INTERVAL_S) is None
    t = 1.001 + 2 * MAX_SYNC_INTERVAL_S + 0.002
    node.handle(sync(3), t)  # a regular interval again
    assert node.pre_advance_at(t) == pytest.approx(t + PRE_ADVANCE_AT * 0.002)


class ScriptedBus:
    """A bus on its own clock: ``recv`` returns the next scripted frame once its time has come
    within the timeout (the clock jumps to it), else lets the whole timeout pass. A loop that
    keeps asking for nothing with no time passing (a wake in the past) is failed, not hung."""

    def __init__(self, frames: list[tuple[float, can.Message]]) -> None:
        self.t = 0.0
        self.frames = frames
        self.timeouts: list[tuple[float, float]] = []
        self.sent: list[tuple[float, can.Message]] = []
        self._idle_polls = 0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        assert timeout is not None
        self.timeouts.append((self.t, timeout))
        if self.frames and self.frames[0][0] <= self.t + timeout:
            t, msg = self.frames.pop(0)
            self.t = max(self.t, t)
            self._idle_polls = 0
            return msg
        self._idle_polls = self._idle_polls + 1 if timeout == 0.0 else 0
        assert self._idle_polls < 10, f"the loop spins at t={self.t}"
        self.t += timeout
        return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((self.t, msg))


@pytest.mark.parametrize("n_nodes", [1, 2])
def test_each_sync_after_the_second_finds_the_plant_a_quarter_period_short(
        n_nodes: int) -> None:
    syncs = [k * PERIOD for k in range(6)]
    bus = ScriptedBus([(t, sync(k)) for k, t in enumerate(syncs)])
    nodes = [DriveNode(bus, replace(EmulatorConfig(), bus=replace(BusConfig(), node_id=n)),
                       clock=lambda: bus.t) for n in range(1, n_nodes + 1)]
    behind: list[tuple[int, float, float]] = []  # node, Sync time, plant time on arrival
    for node in nodes:
        def handle(msg: can.Message, now: float, node: DriveNode = node,
                   inner=node.handle) -> None:
            if PROTO.decode(msg.arbitration_id, bytes(msg.data))[0] == "Sync":
                behind.append((node.proto.node_id, now, node.plant_clock.t or 0.0))
            inner(msg, now)
        node.handle = handle  # type: ignore[method-assign]
    loop = nodes[0] if n_nodes == 1 else DriveBank(nodes, clock=lambda: bus.t)
    loop.run(lambda: bus.t >= syncs[-1] + 0.5 * PERIOD)
    assert [t for _n, t, _p in behind] == [t for t in syncs for _ in nodes]
    for node_id, t, plant_t in behind:
        if t >= syncs[2]:  # two Syncs give the interval; from the third on, anticipated
            assert t - plant_t == pytest.approx((1 - PRE_ADVANCE_AT) * PERIOD), (node_id, t)
        elif t > 0.0:
            assert t - plant_t == pytest.approx(PERIOD), (node_id, t)  # a whole period
    # The wake is asked for exactly: between Syncs, the loop's timeout ends at the mark.
    marks = {round(t + PRE_ADVANCE_AT * PERIOD, 9) for t in syncs[1:-1]}
    ends = {round(t0 + dt, 9) for t0, dt in bus.timeouts}
    assert marks <= ends
    # ... and the plants keep exact time: whole steps, none lost or doubled.
    for node in nodes:
        assert node.plant.time == pytest.approx(round(node.plant_clock.t / H) * H)


def cmd(current: float, enable: int = 1) -> can.Message:
    fid, data = PROTO.encode("CurrentCommand", {"Current": current, "Counter": 0,
                                                "Enable": enable})
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def test_the_poll_is_5_ms_or_half_the_watchdog_and_the_loop_stops_after_its_duration() -> None:
    for watchdog_ms, poll in ((50.0, 0.005), (4.0, 0.002)):
        bus = ScriptedBus([])
        node = DriveNode(bus, replace(EmulatorConfig(), drive=replace(
            EmulatorConfig().drive, watchdog_ms=watchdog_ms)), clock=lambda b=bus: b.t)
        bus.t = 10.0  # the duration counts from the start, not from 0
        node.run(lambda: False, duration=0.0205)
        assert all(dt == pytest.approx(poll) for _t, dt in bus.timeouts), watchdog_ms
        assert bus.t == pytest.approx(10.0 + poll * math.ceil(0.0205 / poll))


def test_a_delayed_frame_goes_out_when_due_even_before_the_pre_advance_mark() -> None:
    bus = ScriptedBus([(0.0, sync(0)), (PERIOD, sync(1))])
    node = DriveNode(bus, EmulatorConfig(), clock=lambda: bus.t)
    late = PROTO.encode("DriveFeedback", {"Position": 7, "Velocity": 0.0, "Counter": 9,
                                           "Enabled": 0, "Fault": 0, "EncoderError": 0})
    due = PERIOD + 0.3 * PERIOD  # before the mark at 1.75 periods
    node.pending.append((due, 1, *late))
    node.run(lambda: bus.t >= 3 * PERIOD)
    (t_late,) = [t for t, m in bus.sent if bytes(m.data) == late[1]]
    assert t_late == pytest.approx(due)
    assert round(PERIOD + PRE_ADVANCE_AT * PERIOD, 9) in {round(t0 + dt, 9)
                                                          for t0, dt in bus.timeouts}


def test_frames_queued_through_a_stall_are_handled_before_the_watchdog_looks() -> None:
    """The command sent during the drive's stall was waiting in the socket: it counts."""
    bus = ScriptedBus([(0.0, cmd(1.0)), (0.04, cmd(1.0)), (0.045, cmd(1.0))])
    node = DriveNode(bus, EmulatorConfig(), clock=lambda: bus.t)
    ticks: list[tuple[float, int]] = []
    tick = node.tick

    def spy(now: float) -> None:
        ticks.append((now, node.counts["command"]))
        tick(now)
    node.tick = spy  # type: ignore[method-assign]
    real_recv = bus.recv

    def stalled(timeout: float | None = None) -> can.Message | None:
        if 0.035 <= bus.t < 0.06:  # the drive's process stalled 25 ms: both arrived meanwhile
            bus.t = 0.06
        return real_recv(timeout)
    bus.recv = stalled  # type: ignore[method-assign]
    node.run(lambda: bus.t >= 0.07)
    # At 0.06, 60 ms after the first command: both later ones handled before that tick.
    assert next(n for t, n in ticks if t >= 0.06) == 3
    assert node.state == ENABLED and node.faults == {}
