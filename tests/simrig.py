"""Simulated-time rig: sarcd's Daemon and the emulator's DriveNodes on one simulated timeline.

The threaded rig (tests/harness.py) shares the GIL and the wall clock with whatever else the
machine runs, so its counts carry the scheduler's noise: on a busy machine a 2 % drop test
counted 104 misses for 15 drops. Here the daemon's clock and sleep, the drive's clock and the
bus are one timeline. Every frame lands a fixed latency after it was sent, the drive is ticked
as its own loop would tick it (every millisecond, and when a delayed frame is due), and nothing
else runs: each count in the summary is the injection's, exactly. What real scheduling does to
the loop is tested with two processes (test_link_twoproc.py) and in the vcan guest.

Used by the tests that pin behaviour to exact figures, and by mutation testing
(scripts/mutations.py, scripts/mutmut.sh), which needs verdicts that do not move with the load.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import can

from drive_emulator.config import EmulatorConfig
from drive_emulator.faults import FaultConfig
from drive_emulator.node import DriveNode
from sarcd.daemon import Daemon, DaemonConfig
from tests.busrig import Frame
from tests.harness import PROTO

TICK = 1e-3  # the drive thread's poll, in simulated seconds
LATENCY = 100e-6  # send to arrival, every frame


@dataclass(order=True)
class _Event:
    t: float
    seq: int
    to: str = field(compare=False)  # "drive", "sarcd" or "action"
    item: object = field(compare=False)  # a can.Message, or a callable for "action"


class _DriveSide:
    """The bus as the drive node sees it: what it sends goes onto the shared timeline."""

    def __init__(self, rig: SimBus) -> None:
        self.rig = rig

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.rig.post("drive", msg)


class SimBus(can.BusABC):
    """sarcd's bus, and the timeline: the drive node, the wire, scheduled actions, a log."""

    def __init__(self, emulator: EmulatorConfig | list[EmulatorConfig] | None = None,
                 latency: float = LATENCY, tick: float = TICK, mute_until: float = 0.0,
                 gone_at: float | None = None) -> None:
        self.t = 0.0
        self.mute_until = mute_until  # a drive still booting: it hears, says nothing
        self.gone_at = gone_at  # the interface vanishes: sarcd's receive fails from then on
        self.latency, self.tick_period = latency, tick
        self.events: list[_Event] = []
        self._seq = itertools.count()
        self.inbox: list[can.Message] = []  # delivered to sarcd, not yet received
        self.log: list[tuple[float, str, can.Message]] = []  # (time, sender, frame)
        # One drive per configuration (one per axis), all on this one bus and timeline.
        emus = emulator if isinstance(emulator, list) else [emulator or EmulatorConfig()]
        self.nodes = [DriveNode(_DriveSide(self), e, clock=lambda: self.t) for e in emus]
        self.node = self.nodes[0]
        self.next_tick = 0.0
        # Extra time lost in each of sarcd's sleeps, from the sleep's start time: a frozen
        # process, while the drive and the wire go on.
        self.stall: Callable[[float], float] = lambda _t: 0.0
        super().__init__(channel="sim")

    # -- the timeline ------------------------------------------------------------------------
    def clock(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.advance(dt + self.stall(self.t))

    def advance(self, dt: float) -> None:
        self.advance_to(self.t + max(0.0, dt))

    def at(self, t: float, action: Callable[[], None]) -> None:
        """Run ``action`` when the timeline reaches ``t`` (e.g. a reload request mid-run)."""
        heapq.heappush(self.events, _Event(t, next(self._seq), "action", action))

    def post(self, sender: str, msg: can.Message) -> None:
        if sender == "drive" and self.t < self.mute_until:
            return
        msg = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                          is_extended_id=msg.is_extended_id,
                          is_remote_frame=msg.is_remote_frame, timestamp=self.t)
        self.log.append((self.t, sender, msg))
        to = "sarcd" if sender != "sarcd" else "drive"
        heapq.heappush(self.events, _Event(self.t + self.latency, next(self._seq), to, msg))

    def inject(self, msg: can.Message) -> None:
        """A frame from some other node on the bus, now."""
        self.post("other", msg)

    def _next_drive_time(self) -> float:
        return min([self.next_tick] + [n.pending[0][0] for n in self.nodes if n.pending])

    def advance_to(self, target: float) -> None:
        """Run the drive, the wire and the actions up to ``target``; sarcd's inbox fills as
        frames land."""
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
                    for node in self.nodes:
                        node.handle(ev.item, self.t)
                elif ev.to == "sarcd":
                    self.inbox.append(ev.item)
                else:
                    ev.item()
            else:
                for node in self.nodes:
                    node.tick(self.t)
                if self.t >= self.next_tick:
                    self.next_tick = self.t + self.tick_period
        self.t = max(self.t, target)

    # -- sarcd's side -----------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.post("sarcd", msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # BusABC.recv re-polls until its wall-clock timeout: on this timeline that would let
        # simulated time run on, so the whole receive is ours.
        if self.gone_at is not None and self.t >= self.gone_at:
            raise can.CanOperationError("Network is down", error_code=100)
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
    def node_frames(self) -> list[tuple[str, int, dict[str, float]]]:
        """Every decodable frame sent, in order, as (name, node, values)."""
        out = []
        for _t, _who, msg in self.log:
            try:
                out.append(PROTO.decode(msg.arbitration_id, bytes(msg.data)))
            except ValueError:
                continue
        return out

    def frames(self, sender: str | None = None) -> list[Frame]:
        """Every decodable frame sent (by ``sender`` if given), in order, with its time."""
        out = []
        for t, who, msg in self.log:
            if sender is not None and who != sender:
                continue
            try:
                name, _node, values = PROTO.decode(msg.arbitration_id, bytes(msg.data))
            except ValueError:
                continue
            out.append(Frame(t, name, values))
        return out


@dataclass
class Run:
    rc: int
    summary: dict
    frames: list[Frame]  # every frame on the bus, in order
    drive: DriveNode
    daemon: Daemon
    bus: SimBus
    healthy: int = 0  # cycles that fed the service watchdog
    drives: list[DriveNode] = field(default_factory=list)  # every drive, by axis


def sim_config(rate_hz: float = 250.0, **loop: float) -> DaemonConfig:
    """sarcd's defaults at ``rate_hz``: nothing stalls here, so no tolerance is added."""
    cfg = DaemonConfig()
    return replace(cfg, loop=replace(cfg.loop, rate_hz=rate_hz, **loop))


def run(cfg: DaemonConfig | None = None, faults: FaultConfig | None = None,
        duration: float = 2.0, stall: Callable[[float], float] | None = None,
        before: Callable[[SimBus, DriveNode], None] | None = None,
        during: Callable[[Daemon, SimBus], None] | None = None,
        emulator: EmulatorConfig | list[EmulatorConfig] | None = None, mute_until: float = 0.0,
        gone_at: float | None = None, latency: float = LATENCY, **daemon_kw) -> Run:
    """One run of sarcd against the emulated drive on the simulated timeline.

    ``before(bus, drive)`` acts before sarcd starts; ``during(daemon, bus)`` before its loop
    (use ``bus.at(t, ...)`` to act mid-run); ``stall(t)`` freezes sarcd in its sleeps;
    ``mute_until`` keeps the drive silent until then; ``gone_at`` takes the interface away;
    ``latency`` is every frame's time from send to arrival.
    """
    emu = emulator or EmulatorConfig()
    if faults is not None:  # the first drive's (give each drive its own in ``emulator``)
        emu = [replace(emu[0], faults=faults), *emu[1:]] if isinstance(emu, list) else \
            replace(emu, faults=faults)
    bus = SimBus(emu, latency=latency, mute_until=mute_until, gone_at=gone_at)
    if stall is not None:
        bus.stall = stall
    if before is not None:
        before(bus, bus.node)
    healthy = [0]

    def ping() -> None:
        healthy[0] += 1

    d = Daemon(bus, cfg or sim_config(), clock=bus.clock, sleep=bus.sleep,
               on_healthy_cycle=ping, **daemon_kw)
    if during is not None:
        during(d, bus)
    rc = d.run(duration=duration)
    bus.advance(10 * bus.latency + TICK)  # the last frames land and the drive handles them
    bus.shutdown()  # nothing to release; its log stays readable
    return Run(rc, d.summary(), bus.frames(), bus.node, d, bus, healthy[0], bus.nodes)
