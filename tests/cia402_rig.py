"""The cia402 rig: sarcd's cia402 link and emulated drives in one process over a python-can
virtual bus, the drives served by a thread; ``make_rig`` builds one and tears it down."""

from __future__ import annotations

import copy
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator

import can
import pytest

from drive_emulator.cia402 import Cia402Config, Cia402Drive, serve
from sarcd.host.bus import DropOwnEchoes
from sarcd.link.base import Sample
from sarcd.link.cia402 import Cia402Link, Cia402LinkConfig

PERIOD = 0.004  # 250 Hz: two threads of one process on a shared 2-core machine
# Generous waits: the drive is a thread of this process, and other processes load the machine
# (load average 9 on 2 cores has starved a thread here for over a second).
SDO_S, ARM_S = 2.0, 5.0


class Echoing(can.BusABC):
    """A virtual bus that hands each frame back to its sender as udp_multicast does: with the
    sender's ``channel`` tag intact (python-can's own receive_own_messages replaces it), which
    is what DropOwnEchoes tells its own frames by."""

    def __init__(self, channel: str) -> None:
        self.inner = can.Bus(interface="virtual", channel=channel)
        self.own: deque[can.Message] = deque()
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)
        self.own.append(copy.copy(msg))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.own:
            return self.own.popleft(), False
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


class Rig:
    def __init__(self, link_cfg: Cia402LinkConfig, drive_cfg: Cia402Config,
                 nodes: tuple[int, ...], echo: bool = False) -> None:
        self.channel = channel = f"cia402-link-{uuid.uuid4()}"
        # echo: each side also receives its own frames, as on udp_multicast; the drive copes
        # alone, sarcd through open_bus's DropOwnEchoes, as it runs there.
        self.drive_bus = can.Bus(interface="virtual", channel=channel,
                                 receive_own_messages=echo)
        self.drives = [Cia402Drive(self.drive_bus, n, drive_cfg) for n in nodes]
        self.link_bus = DropOwnEchoes(Echoing(channel)) if echo else \
            can.Bus(interface="virtual", channel=channel)
        self.link = Cia402Link(self.link_bus, nodes, PERIOD, link_cfg)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=serve, args=(self.drive_bus, self.drives,
                                                           self.stop.is_set), daemon=True)

    def start(self) -> Rig:
        self.thread.start()
        return self

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(5.0)
        self.drive_bus.shutdown()
        self.link_bus.shutdown()

    def cycles(self, n: int, law: Callable[[int, float, Sample], float] | None = None
               ) -> list[dict[int, Sample]]:
        """n cycles on absolute deadlines; law(node, t, sample) -> current (default 0 A)."""
        out = []
        t0 = time.monotonic()
        for k in range(n):
            start = t0 + k * PERIOD
            self.link.start_cycle(k)
            samples = self.link.collect(start + 0.7 * PERIOD)
            for nid, s in samples.items():
                self.link.command(nid, law(nid, k * PERIOD, s) if law else 0.0, True)
            out.append(samples)
            delay = start + PERIOD - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        return out


@pytest.fixture
def make_rig() -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(link_cfg: Cia402LinkConfig | None = None, drive_cfg: Cia402Config | None = None,
             nodes: tuple[int, ...] = (1,), start: bool = True, echo: bool = False) -> Rig:
        # The drive's SYNC watch at 0.5 s, not 50 ms, unless a test is about it: this VM
        # stalls a thread for tens of ms, and that is not what these tests look at.
        rig = Rig(link_cfg or Cia402LinkConfig(sdo_timeout=SDO_S), drive_cfg or Cia402Config(
            sync_timeout_ms=500.0), nodes, echo)
        rigs.append(rig)
        return rig.start() if start else rig

    yield make
    for rig in rigs:
        rig.link.disarm()
        rig.close()


def samples_of(hist: list[dict[int, Sample]], nid: int) -> int:
    return sum(nid in h for h in hist)


def last_sample(hist: list[dict[int, Sample]], nid: int) -> Sample:
    return next(h[nid] for h in reversed(hist) if nid in h)


def cycles_until(rig: Rig, done: Callable[[list[dict[int, Sample]]], bool],
                 law: Callable[[int, float, Sample], float] | None = None,
                 patience: float = 30.0, batch: int = 5) -> list[dict[int, Sample]]:
    """Cycles in batches until done(history); the patience is this test's, not a figure of
    the drive's."""
    hist: list[dict[int, Sample]] = []
    deadline = time.monotonic() + patience
    while not done(hist):
        assert time.monotonic() < deadline, f"not done after {len(hist)} cycles"
        hist += rig.cycles(batch, law)
    return hist
