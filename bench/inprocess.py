"""The in-process rig: drive-emulator nodes in a thread and a sarcd loop on one python-can
virtual bus. bench/faults.py runs on it; the tests build on it through tests/harness.py."""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace

import can

from drive_emulator.bank import DriveBank
from drive_emulator.config import DriveParams, EmulatorConfig
from drive_emulator.node import DriveNode
from sarcd.daemon import Daemon, DaemonConfig

_channels = itertools.count()


def new_channel() -> str:
    return f"sarcd-test-{next(_channels)}"


# The threaded rig rides through stalls of this long on either side: the two threads share a
# GIL and a busy machine (a CPU-bound process beside the suite stalled them over 50 ms). Exact
# behaviour at the limits is tested on the simulated timeline (tests/simrig.py).
STALL_S = 0.25
TOLERANT_DRIVE = EmulatorConfig(drive=DriveParams(watchdog_ms=STALL_S * 1e3))


@contextmanager
def _in_thread(bus: can.BusABC, run: Callable[[Callable[[], bool]], None]) -> Iterator[None]:
    """``run(should_stop)`` in a thread until the block ends; then the bus is shut down."""
    stop = threading.Event()
    th = threading.Thread(target=run, args=(stop.is_set,), daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(timeout=5)
        bus.shutdown()


@contextmanager
def drive(channel: str, cfg: EmulatorConfig | None = None) -> Iterator[DriveNode]:
    bus = can.Bus(interface="virtual", channel=channel)
    node = DriveNode(bus, cfg or TOLERANT_DRIVE)
    with _in_thread(bus, node.run):
        yield node


@contextmanager
def drives(channel: str, cfgs: list[EmulatorConfig]) -> Iterator[list[DriveNode]]:
    """Several drives (each its node id from its config) in one thread, as drive-emulator
    --nodes runs them."""
    bus = can.Bus(interface="virtual", channel=channel)
    nodes = [DriveNode(bus, c) for c in cfgs]
    with _in_thread(bus, DriveBank(nodes).run):
        yield nodes


def daemon_config(rate_hz: float = 500.0, **loop: float) -> DaemonConfig:
    """The rig's sarcd: STALL_S of missed cycles before FeedbackLost (125 at 500 Hz); tests of
    the trip itself set their own."""
    cfg = DaemonConfig()
    loop = {"max_missed_feedback": round(STALL_S * rate_hz), **loop}
    return replace(cfg, loop=replace(cfg.loop, rate_hz=rate_hz, **loop))


@contextmanager
def daemon(channel: str, cfg: DaemonConfig | None = None) -> Iterator[Daemon]:
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        yield Daemon(bus, cfg or daemon_config())
    finally:
        bus.shutdown()
