"""The native profile's drives in one process on one bus: each its own plant, watchdog, faults
and heartbeat; one receive loop hands each frame to the drive its ID names (a Sync to every
one)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import can

from drive_emulator.faults import FaultConfig
from drive_emulator.node import DriveNode, receive_ids
from sarcd.frames.native import NODE_MASK, native_protocol
from sarcd.host.rt import freeze_heap
from sarcd.schema import as_dict

if TYPE_CHECKING:
    from drive_emulator.config import EmulatorConfig

log = logging.getLogger("drive-emulator")


@dataclass(frozen=True)
class NativeDrive:
    """The native profile's drive is the top-level ``drive:`` and ``faults:`` sections."""


class DriveBank:
    def __init__(self, nodes: Sequence[DriveNode],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.nodes = list(nodes)
        self.bus = self.nodes[0].bus
        self.clock = clock
        self.by_node = {n.proto.node_id: n for n in self.nodes}
        proto = self.nodes[0].proto
        self._sync_function = proto["Sync"].function

    def _targets(self, arbitration_id: int) -> Sequence[DriveNode]:
        if arbitration_id == self._sync_function:
            return self.nodes  # the one Sync for every node
        node = self.by_node.get(arbitration_id & NODE_MASK)
        return (node,) if node is not None else self.nodes[:1]  # the first counts strangers

    def run(self, should_stop: Callable[[], bool], duration: float | None = None) -> None:
        """Serve the bus until ``should_stop()`` or ``duration`` seconds have passed."""
        freeze_heap()
        start = self.clock()
        poll = min(min(0.005, 0.5 * n.cfg.drive.watchdog_ms * 1e-3) for n in self.nodes)
        while not should_stop():
            now = self.clock()
            due = [t for n in self.nodes if (t := n.next_wake(now)) is not None]
            wait = poll if not due else max(0.0, min(poll, min(due) - now))
            msg = self.bus.recv(timeout=wait)
            # As on one drive: everything queued is handled before the watchdogs look.
            while msg is not None:
                now = self.clock()
                for node in self._targets(msg.arbitration_id):
                    node.handle(msg, now)
                msg = self.bus.recv(timeout=0.0)
            now = self.clock()
            for node in self.nodes:
                node.tick(now)
            if duration is not None and now - start >= duration:
                break


def native_receive_ids(nodes: Sequence[int]) -> list[int]:
    """What the native drives at ``nodes`` receive: their kernel filters on SocketCAN, so that
    other traffic never wakes the emulator, as a real drive's acceptance filter keeps it from
    its CPU."""
    return receive_ids(native_protocol(), nodes)


def emulate(bus: can.BusABC, _params: NativeDrive, drives: Sequence[EmulatorConfig],
            should_stop: Callable[[], bool],
            clock: Callable[[], float] = time.monotonic) -> dict[str, dict[str, Any]]:
    """Serve ``drives`` (one single-drive config each) until ``should_stop()``; what each did,
    by node."""
    nodes = [DriveNode(bus, d, clock=clock) for d in drives]
    for node in nodes:
        if node.inject.active:
            log.warning("FAULT INJECTION ACTIVE on node %d: %s", node.proto.node_id,
                        {k: v for k, v in as_dict(node.cfg.faults).items()
                         if v != getattr(FaultConfig(), k)})
    (nodes[0] if len(nodes) == 1 else DriveBank(nodes, clock)).run(should_stop)
    return {str(n.proto.node_id): {"frames": dict(n.counts), "faults": dict(n.faults),
                                   "injected": dict(n.inject.injected), "state": n.state}
            for n in nodes}
