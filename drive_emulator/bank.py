"""Several emulated drives in one process on one bus: each its own plant, watchdog, faults and
heartbeat; one receive loop hands each frame to the drive its ID names (a Sync to every one)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from drive_emulator.node import DriveNode
from sarcd.frames.native import NODE_MASK
from sarcd.host.rt import freeze_heap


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
