"""Simulated-time rig: sarcd's Daemon and the emulator's DriveNode on one simulated timeline.

The threaded rig (tests/harness.py) shares the GIL and the wall clock with whatever else the
machine runs, so its counts carry the scheduler's noise: on a busy machine a 2 % drop test
counted 104 misses for 15 drops. Here the daemon's clock and sleep, the drive's clock and the
bus are one timeline. Every frame arrives a fixed latency after it was sent, the drive is
ticked as its own loop would tick it, and nothing else runs: each count in the summary is the
injection's, exactly. What real scheduling does to the loop is tested with two processes
(test_link_twoproc.py) and in the vcan guest.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass, field

import can

from drive_emulator.config import EmulatorConfig
from drive_emulator.node import DriveNode
from sarcd.daemon import Daemon, DaemonConfig
from tests.harness import PROTO


@dataclass(order=True)
class _Event:
    t: float
    seq: int
    to: str = field(compare=False)  # "drive" or "sarcd"
    msg: can.Message = field(compare=False)


class _DriveSide:
    """The bus as the drive node sees it: what it sends goes onto the shared timeline."""

    def __init__(self, rig: SimBus) -> None:
        self.rig = rig

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.rig.post("drive", msg)


class SimBus(can.BusABC):
    """sarcd's bus; owns the timeline, the drive node and a log of every frame sent."""

    def __init__(self, emulator: EmulatorConfig | None = None, latency: float = 100e-6,
                 tick: float = 1e-3) -> None:
        self.t = 0.0
        self.latency, self.tick_period = latency, tick
        self.events: list[_Event] = []
        self._seq = itertools.count()
        self.inbox: list[can.Message] = []  # delivered to sarcd, not yet received
        self.log: list[tuple[float, str, can.Message]] = []  # (time, sender, frame)
        self.node = DriveNode(_DriveSide(self), emulator or EmulatorConfig(),
                              clock=lambda: self.t)
        self.next_tick = 0.0
        self.stalls: list[tuple[float, float]] = []  # (at, for): sarcd's process frozen
        super().__init__(channel="sim")

    # -- the timeline ------------------------------------------------------------------------
    def clock(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.advance_to(self.t + max(0.0, dt))

    def post(self, sender: str, msg: can.Message) -> None:
        msg = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                          is_extended_id=msg.is_extended_id, timestamp=self.t)
        self.log.append((self.t, sender, msg))
        to = "sarcd" if sender == "drive" else "drive"
        heapq.heappush(self.events, _Event(self.t + self.latency, next(self._seq), to, msg))

    def _next_drive_time(self) -> float:
        t = self.next_tick
        if self.node.pending:
            t = min(t, self.node.pending[0][0])
        return t

    def advance_to(self, target: float) -> None:
        """Run the drive and the wire up to ``target``; sarcd's inbox fills as frames land."""
        while True:
            t_ev = self.events[0].t if self.events else float("inf")
            t_drive = self._next_drive_time()
            t = min(t_ev, t_drive)
            if t > target:
                break
            self.t = max(self.t, t)
            if t_ev <= t_drive:
                ev = heapq.heappop(self.events)
                if ev.to == "drive":
                    self.node.handle(ev.msg, self.t)
                else:
                    self.inbox.append(ev.msg)
            else:
                self.node.tick(self.t)
                if self.t >= self.next_tick:
                    self.next_tick = self.t + self.tick_period
        self.t = max(self.t, target)

    # -- sarcd's side -----------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.post("sarcd", msg)
        self._stall()

    def _stall(self) -> None:
        """A scheduled freeze of sarcd's process: time (and the drive) goes on without it."""
        while self.stalls and self.stalls[0][0] <= self.t:
            _, length = self.stalls.pop(0)
            self.advance_to(self.t + length)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # BusABC.recv re-polls until its wall-clock timeout: on this timeline that would let
        # simulated time run on, so the whole receive is ours.
        deadline = self.t + (timeout if timeout is not None else 3600.0)
        while not self.inbox:
            t_next = min(self.events[0].t if self.events else float("inf"),
                         self._next_drive_time())
            if t_next > deadline:
                self.advance_to(deadline)
                break
            self.advance_to(t_next)
        return self.inbox.pop(0) if self.inbox else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False

    # -- what happened ----------------------------------------------------------------------
    def frames(self, sender: str | None = None) -> list[tuple[float, str, dict[str, float]]]:
        """Every decodable frame sent (by ``sender`` if given): (time, name, values)."""
        out = []
        for t, who, msg in self.log:
            if sender is not None and who != sender:
                continue
            try:
                name, _node, values = PROTO.decode(msg.arbitration_id, bytes(msg.data))
            except ValueError:
                continue
            out.append((t, name, values))
        return out


def run(cfg: DaemonConfig, emulator: EmulatorConfig | None = None, duration: float = 3.0,
        **bus_kw: float) -> tuple[Daemon, SimBus, int]:
    """One daemon run on the simulated timeline; returns the daemon, the bus and the exit code."""
    bus = SimBus(emulator, **bus_kw)
    d = Daemon(bus, cfg, clock=bus.clock, sleep=bus.sleep)
    rc = d.run(duration=duration)
    bus.advance_to(bus.t + 10 * bus.latency)  # the last frames land
    bus.shutdown()  # nothing to release; its log stays readable
    return d, bus, rc
