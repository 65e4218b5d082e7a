"""In-process rig: a drive-emulator thread and a sarcd loop on one python-can virtual bus."""

from __future__ import annotations

import itertools
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace

import can
import numpy as np

from drive_emulator.bank import DriveBank
from drive_emulator.config import DriveParams, EmulatorConfig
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


# The threaded rig rides through stalls of this long on either side: the two threads share a
# GIL and a busy machine (a CPU-bound process beside the suite stalled them over 50 ms). Exact
# behaviour at the limits is tested on the simulated timeline (tests/simrig.py).
STALL_S = 0.25
TOLERANT_DRIVE = EmulatorConfig(drive=DriveParams(watchdog_ms=STALL_S * 1e3))


@contextmanager
def drive(channel: str, cfg: EmulatorConfig | None = None) -> Iterator[DriveNode]:
    bus = can.Bus(interface="virtual", channel=channel)
    node = DriveNode(bus, cfg or TOLERANT_DRIVE)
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
    """The tests' sarcd: STALL_S of missed cycles before FeedbackLost (125 at 500 Hz); tests of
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


def settled_rms(cols: dict[str, np.ndarray], period: float, since: float,
                settle: float = 0.05) -> tuple[float, float]:
    """RMS of e over the rows from ``since`` on that lie ``settle`` s or more after any stall
    (skipped slots and missed cycles leave no row; one lone held cycle barely moves e, the
    drop tests show, so a stall is two or more), and the share of the window those rows
    cover. A threaded run on a busy machine stalls now and then; this judges the law on what
    the loop actually executed."""
    t, e = cols["t"], cols["e"]
    gap_end = np.full(len(t), -np.inf)
    gaps = np.flatnonzero(np.diff(t) > 2.5 * period) + 1
    for g in gaps:
        gap_end[g:] = t[g]
    keep = (t >= since) & (t - gap_end >= settle)
    window = int(np.rint((t[-1] - since) / period)) + 1 if len(t) else 0
    if not keep.any():
        return float("nan"), 0.0
    return float(np.sqrt(np.mean(e[keep] ** 2))), float(keep.sum()) / max(window, 1)
