"""sarcd and the drive emulator in one thread on simulated time: deterministic and fast.

The daemon gets a clock and a sleep that move a shared simulated time; its bus hands each frame
straight to the DriveNode at that time, and the drive's frames land in the daemon's inbox. While
the daemon sleeps or waits for a frame, time advances in 1 ms steps and the drive ticks
(watchdog, heartbeat, delayed frames), as its own thread would. Nothing depends on how fast or
how loaded the machine is, so counts are exact: what the drive injected is what sarcd counted.

Used by the tests that pin behaviour to exact figures, and by mutation testing (scripts/
mutmut.sh), which needs tests whose verdict does not move with the machine's load.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace

import can

from drive_emulator.config import EmulatorConfig
from drive_emulator.faults import FaultConfig
from drive_emulator.node import DriveNode
from sarcd.daemon import Daemon, DaemonConfig
from tests.busrig import Frame
from tests.harness import PROTO

TICK = 1e-3  # the drive thread's poll, in simulated seconds


class SimTime:
    def __init__(self) -> None:
        self.t = 0.0
        self.drive: DriveNode | None = None
        self.stall: Callable[[float], float] = lambda _t: 0.0  # extra time lost in a sleep
        self.events: list[tuple[float, Callable[[], None]]] = []  # (time, action), in order

    def at(self, t: float, action: Callable[[], None]) -> None:
        self.events.append((t, action))
        self.events.sort(key=lambda e: e[0])

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float, until: Callable[[], bool] = lambda: False) -> None:
        """Let ``dt`` pass, the drive ticking every TICK, or less if ``until()`` turns true."""
        end = self.t + max(dt, 0.0)
        while self.t < end and not until():
            self.t = min(end, self.t + TICK)
            while self.events and self.events[0][0] <= self.t:
                self.events.pop(0)[1]()
            if self.drive is not None:
                self.drive.tick(self.t)

    def sleep(self, dt: float) -> None:
        self.advance(dt + self.stall(self.t))


class _Log:
    """Every frame on the simulated bus, in order, with its time: the spy's view."""

    def __init__(self, time: SimTime) -> None:
        self.time, self.frames = time, []

    def add(self, msg: can.Message) -> None:
        try:
            name, _node, values = PROTO.decode(msg.arbitration_id, bytes(msg.data))
        except ValueError:
            return
        self.frames.append(Frame(self.time.t, name, values))


class DaemonEnd(can.BusABC):
    def __init__(self, time: SimTime, log: _Log) -> None:
        self.time, self.log = time, log
        self.inbox: deque[can.Message] = deque()
        self.drive: DriveNode | None = None
        super().__init__(channel="sim")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.log.add(msg)
        if self.drive is not None:
            self.drive.handle(msg, self.time.t)

    def inject(self, msg: can.Message) -> None:
        """A frame from some other node on the bus."""
        self.log.add(msg)
        self.inbox.append(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # BusABC.recv would measure the timeout on the wall clock; this one is simulated.
        if not self.inbox and timeout:
            self.time.advance(timeout, until=lambda: bool(self.inbox))
        return self.inbox.popleft() if self.inbox else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False


class GoneAfter(DaemonEnd):
    """The daemon's end of a bus whose interface vanishes at ``t_gone``: receive fails."""

    def __init__(self, time: SimTime, log: _Log, t_gone: float) -> None:
        super().__init__(time, log)
        self.t_gone = t_gone

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.time.t >= self.t_gone:
            raise can.CanOperationError("Network is down", error_code=100)
        return super().recv(timeout)


class DriveEnd(can.BusABC):
    def __init__(self, daemon_end: DaemonEnd, mute_until: float = 0.0) -> None:
        self.peer, self.mute_until = daemon_end, mute_until
        super().__init__(channel="sim")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.peer.time.t < self.mute_until:  # a drive still booting: it hears, says nothing
            return
        self.peer.log.add(msg)
        self.peer.inbox.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


@dataclass
class Run:
    rc: int
    summary: dict
    frames: list[Frame]
    drive: DriveNode
    healthy: int = 0


def sim_config(rate_hz: float = 250.0, **loop: float) -> DaemonConfig:
    cfg = DaemonConfig()
    return replace(cfg, loop=replace(cfg.loop, rate_hz=rate_hz, **loop))


def run(cfg: DaemonConfig | None = None, faults: FaultConfig | None = None,
        duration: float = 2.0, stall: Callable[[float], float] | None = None,
        before: Callable[[DaemonEnd, DriveNode, SimTime], None] | None = None,
        during: Callable[[Daemon, DaemonEnd, SimTime], None] | None = None,
        mute_until: float = 0.0, gone_at: float | None = None, **daemon_kw) -> Run:
    """One run of sarcd against the emulated drive on simulated time."""
    time = SimTime()
    log = _Log(time)
    end = DaemonEnd(time, log) if gone_at is None else GoneAfter(time, log, gone_at)
    node = DriveNode(DriveEnd(end, mute_until),
                     replace(EmulatorConfig(), faults=faults or FaultConfig()), clock=time)
    end.drive = time.drive = node
    if stall is not None:
        time.stall = stall
    if before is not None:
        before(end, node, time)
    counter = {"healthy": 0}

    def healthy() -> None:
        counter["healthy"] += 1

    d = Daemon(end, cfg or sim_config(), clock=time, sleep=time.sleep,
               on_healthy_cycle=healthy, **daemon_kw)
    if during is not None:
        during(d, end, time)  # e.g. time.at(1.0, ...) to act on the daemon mid-run
    rc = d.run(duration=duration)
    time.advance(0.01)  # the drive handles what came last
    return Run(rc, d.summary(), log.frames, node, counter["healthy"])
