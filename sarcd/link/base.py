"""The drive-link seam: what the daemon needs of a drive, in meaning rather than frames.

A link serves every node of one profile on one bus. The daemon's cycle is
``start_cycle`` -> ``collect`` -> (law step per axis) -> ``command`` per node (pipelined, the
next cycle's ``start_cycle`` follows the commands at once); ``arm`` before the first cycle and
``disarm`` after the last, whatever ended the run. Freshness is judged from what
arrived for this cycle, never from a counter echo: CANopen PDOs and ODrive estimates carry none.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import can


@dataclass(frozen=True)
class Sample:
    """One node's feedback for one cycle, converted to the law's units."""

    q: float  # rad
    qdot: float  # rad/s, the drive's own velocity estimate
    t_rx: float  # monotonic time the frame carrying it was received
    enabled: bool  # the drive's output stage is on
    fault: tuple[str, str] | None = None  # (fault kind, detail) the drive reports with it
    # Not enabled: why, in the drive's own terms, where its state says more than "disabled"
    # (a CiA 402 drive can be OPERATION ENABLED and still not follow the target).
    why_disabled: str | None = None


@dataclass(frozen=True)
class FrameSpec:
    """A frame the link puts on the bus, for the bus-load check and the receive filters."""

    can_id: int
    dlc: int
    per_cycle: float = 0.0  # frames per control cycle
    rate_hz: float = 0.0  # frames per second that do not follow the cycle (heartbeats)
    rx: bool = True  # the daemon receives it (so it belongs in the kernel filters)


def receive_ids(frames: Sequence[FrameSpec]) -> list[int]:
    """The frame IDs the daemon must receive: its kernel receive filters."""
    return sorted({f.can_id for f in frames if f.rx})


class LinkError(RuntimeError):
    """A fault the link sees outside a sample: another master on a node, the bus gone, a
    refusal during bring-up. ``node`` is None when the whole bus is concerned."""

    def __init__(self, node: int | None, kind: str, detail: str) -> None:
        self.node, self.kind, self.detail = node, kind, detail
        where = "bus" if node is None else f"node {node}"
        super().__init__(f"{kind} on {where}: {detail}")


def plain_warn(key: str, fmt: str, *args: object) -> None:
    """``warn`` for a link built outside the daemon, which has no rate limiter: logged as is."""
    logging.getLogger("sarcd.link").warning(fmt, *args)


class Link(ABC):
    """Every node of one profile on one bus."""

    NODES: ClassVar[tuple[int, int]]  # the node ids the profile can address, both ends in
    # Whether the profile's own frames carry sarcd's ControllerStatus (native's DBC has it);
    # where they do not, the daemon sends that frame beside the drive's.
    SENDS_STATUS: ClassVar[bool] = False

    @classmethod
    @abstractmethod
    def build(cls, params: Any, bus: can.BusABC | None, counts_per_rev: Mapping[int, int], *,
              period: float, status_rate_hz: float, clock: Callable[[], float],
              warn: Callable[..., None]) -> Link:
        """The link for these nodes (``counts_per_rev`` by node) from its ``link:`` section's
        parameters, as the daemon builds every profile's. A link built on no bus only
        answers ``frames()``: the receive filters are needed before the bus opens. ``warn``
        takes a rate-limit key, then a logging format and its arguments."""

    def __init__(self, nodes: Sequence[int]) -> None:
        self.nodes = tuple(nodes)
        self.bad_frames: Counter[str] = Counter()  # ignored frames, by kind
        self.send_errors = 0
        self.drive_status: dict[int, dict[str, float]] = {}  # latest drive report, by node

    @abstractmethod
    def frames(self) -> list[FrameSpec]:
        """Everything this link and its drives put on the bus, per cycle or per second."""

    @abstractmethod
    def arm(self, timeout: float) -> None:
        """Bring every node up to the point where commands move the motor; raises LinkError
        naming the node and what refused."""

    @abstractmethod
    def start_cycle(self, k: int) -> None:
        """Whatever starts cycle k on the bus (a Sync, a SYNC, RTR requests, or nothing)."""

    @abstractmethod
    def collect(self, deadline: float) -> dict[int, Sample]:
        """This cycle's fresh samples, by node, waiting until every node has one or the
        (monotonic) deadline passes; a node missing from the result missed this cycle.
        Unusable frames are counted in ``bad_frames``; raises LinkError."""

    @abstractmethod
    def command(self, node: int, current: float, enable: bool) -> None:
        """The node's set-point for this cycle (the law's current, A; the link converts)."""

    def heartbeat(self, node: int, state: int, fault: int, overruns: int,
                  estimates: Mapping[str, float]) -> None:
        """The controller's low-rate status for the node, where the profile has a frame for
        it (``state`` and ``fault`` are the ControllerState and ControllerFault codes)."""
        return None

    @abstractmethod
    def disarm(self) -> None:
        """Zero first, then disable every node. Never raises: it runs on every fault path."""
