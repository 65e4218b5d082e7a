"""In-process rig: a drive-emulator thread and a sarcd loop on one python-can virtual bus."""

from __future__ import annotations

import itertools
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace

import can

from drive_emulator.bank import DriveBank
from drive_emulator.config import EmulatorConfig
from drive_emulator.node import DriveNode
from sarcd.daemon import Daemon, DaemonConfig
from sarcd.protocol import Protocol

_channels = itertools.count()
PROTO = Protocol()


def new_channel() -> str:
    return f"sarcd-test-{next(_channels)}"


class Spy:
    """A third node on the bus that keeps every frame it sees."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)

    def frames(self) -> list[tuple[str, dict[str, float]]]:
        return [(name, values) for name, _node, values in self.frames_by_node()]

    def frames_by_node(self) -> list[tuple[str, int, dict[str, float]]]:
        out = []
        while (msg := self.bus.recv(timeout=0)) is not None:
            try:
                out.append(PROTO.decode(msg.arbitration_id, bytes(msg.data)))
            except ValueError:
                continue
        return out


@contextmanager
def drive(channel: str, cfg: EmulatorConfig | None = None) -> Iterator[DriveNode]:
    bus = can.Bus(interface="virtual", channel=channel)
    node = DriveNode(bus, cfg or EmulatorConfig())
    stop = threading.Event()
    th = threading.Thread(target=node.run, args=(stop.is_set,), daemon=True)
    th.start()
    try:
        yield node
    finally:
        stop.set()
        th.join(timeout=5)
        bus.shutdown()


@contextmanager
def drives(channel: str, cfgs: list[EmulatorConfig]) -> Iterator[list[DriveNode]]:
    """Several drives (each its node id from its config) in one thread, as drive-emulator
    --nodes runs them."""
    bus = can.Bus(interface="virtual", channel=channel)
    nodes = [DriveNode(bus, c) for c in cfgs]
    stop = threading.Event()
    th = threading.Thread(target=DriveBank(nodes).run, args=(stop.is_set,), daemon=True)
    th.start()
    try:
        yield nodes
    finally:
        stop.set()
        th.join(timeout=5)
        bus.shutdown()


def daemon_config(rate_hz: float = 500.0, **loop: float) -> DaemonConfig:
    """The tests' sarcd: 25 missed cycles before FeedbackLost (50 ms at 500 Hz), because this
    VM stalls a thread for tens of ms now and then; tests of the trip itself set it."""
    cfg = DaemonConfig()
    loop = {"max_missed_feedback": 25, **loop}
    return replace(cfg, loop=replace(cfg.loop, rate_hz=rate_hz, **loop))


@contextmanager
def daemon(channel: str, cfg: DaemonConfig | None = None) -> Iterator[Daemon]:
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        yield Daemon(bus, cfg or daemon_config())
    finally:
        bus.shutdown()
