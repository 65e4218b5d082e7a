"""The tests' in-process rig: bench/inprocess.py's drive and sarcd on one virtual bus (its
names are this module's, so a test imports its whole rig from here), a spy, and the judge of a
threaded run's tracking."""

from __future__ import annotations

import can
import numpy as np

from bench.inprocess import (
    STALL_S,
    TOLERANT_DRIVE,
    daemon,
    daemon_config,
    drive,
    drives,
    new_channel,
)
from sarcd.frames.native import Protocol

__all__ = ["PROTO", "STALL_S", "TOLERANT_DRIVE", "Spy", "daemon", "daemon_config", "drive",
           "drives", "new_channel", "settled_rms"]

PROTO = Protocol()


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
