"""What the safety tests read off the bus: every frame with its time, split into cycles.

Built on tests/harness.py's in-process rig; everything here is read from frames on the bus, so
it holds whatever the daemon looks like inside.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can

from tests.harness import PROTO


@dataclass(frozen=True)
class Frame:
    t: float  # the virtual bus's send time (time.time())
    name: str
    values: dict[str, float]


class TimedSpy:
    """A node that keeps every decodable frame on the bus, in bus order, with its time."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.seen: list[Frame] = []

    def frames(self) -> list[Frame]:
        while (msg := self.bus.recv(timeout=0)) is not None:
            try:
                name, _node, values = PROTO.decode(msg.arbitration_id, bytes(msg.data))
            except ValueError:
                continue
            self.seen.append(Frame(msg.timestamp, name, values))
        return self.seen

    def close(self) -> None:
        self.bus.shutdown()


@dataclass
class Cycle:
    """One Sync, whether the drive answered it before the command, and the command sent."""

    counter: int
    t: float
    answered: bool = False
    command: dict[str, float] | None = None
    before: dict[str, float] = field(default_factory=dict)  # the command sent before this one


def cycles(frames: list[Frame]) -> list[Cycle]:
    out: list[Cycle] = []
    prev: dict[str, float] = {}
    for f in frames:
        if f.name == "Sync":
            out.append(Cycle(int(f.values["Counter"]), f.t))
        elif not out:
            if f.name == "CurrentCommand":
                prev = f.values
        elif f.name == "DriveFeedback" and f.values["Counter"] == out[-1].counter and \
                out[-1].command is None:
            out[-1].answered = True
        elif f.name == "CurrentCommand":
            if f.values["Counter"] == out[-1].counter and out[-1].command is None:
                out[-1].command, out[-1].before = f.values, prev
            prev = f.values
    return out


def commands(frames: list[Frame]) -> list[dict[str, float]]:
    return [f.values for f in frames if f.name == "CurrentCommand"]


def from_last_sync(frames: list[Frame]) -> list[dict[str, float]]:
    """The commands sent from the start of the run's last cycle (the fault cycle) to the end."""
    last = max(i for i, f in enumerate(frames) if f.name == "Sync")
    return commands(frames[last:])


def off(cmd: dict[str, float]) -> bool:
    return cmd["Current"] == 0.0 and cmd["Enable"] == 0
