"""In-process emulated ODrives: one thread per axis on a python-can virtual bus, or one axis
on a clock the test sets (``clocked``)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace

import can
import pytest

from drive_emulator.odrive import ODriveAxis, ODriveConfig, run_axes
from drive_emulator.odrive_state import CLOSED_LOOP_CONTROL
from sarcd.frames.odrive import odrive_protocol
from tests.harness import new_channel

PROTO = odrive_protocol()


def odrive_config(**kw: object) -> ODriveConfig:
    """The emulator's defaults with ``axis`` fields given by name (``enable_watchdog=True``)
    and the other fields of ODriveConfig as they are."""
    cfg = ODriveConfig()
    axis_fields = {k: v for k, v in kw.items() if hasattr(cfg.axis, k)}
    top = {k: v for k, v in kw.items() if k not in axis_fields}
    return replace(cfg, axis=replace(cfg.axis, **axis_fields), **top)


@contextmanager
def serving(open_bus: Callable[[], can.BusABC], nodes: Sequence[int],
            cfg: ODriveConfig) -> Iterator[dict[int, ODriveAxis]]:
    """Several axes, each on a bus of its own, served by the emulator's ``run_axes`` (its
    ``--profile odrive`` loop) in a thread until the block exits; the buses are shut down
    after."""
    buses = [open_bus() for _ in nodes]
    axes = {n: ODriveAxis(b, n, cfg) for n, b in zip(nodes, buses, strict=True)}
    stop = threading.Event()
    th = threading.Thread(target=run_axes, args=(list(axes.values()), stop.is_set),
                          daemon=True)
    th.start()
    try:
        yield axes
    finally:
        stop.set()
        th.join(timeout=5)
        for b in buses:
            b.shutdown()


@contextmanager
def odrives(channel: str, nodes: Sequence[int] = (0,),
            cfg: ODriveConfig | None = None) -> Iterator[dict[int, ODriveAxis]]:
    with serving(lambda: can.Bus(interface="virtual", channel=channel), nodes,
                 cfg or ODriveConfig()) as axes:
        yield axes


def frame(name: str, node: int = 4, data: bytes | None = None, rtr: bool = False,
          extended: bool = False, **values: float) -> can.Message:
    """A host's message to an axis: ``values`` encoded, or ``data`` as given, or a request
    (RTR, DLC 8)."""
    fid = PROTO.frame_id(name, node)
    if rtr:
        return can.Message(arbitration_id=fid, is_remote_frame=True, dlc=8,
                           is_extended_id=extended)
    payload = data if data is not None else PROTO[name].encode(values)
    return can.Message(arbitration_id=fid, data=payload, is_extended_id=extended)


class Clocked:
    """One axis (node 4) and a host bus; time advances only when the test says."""

    def __init__(self, start: float = 0.0, **cfg: object) -> None:
        ch = new_channel()
        self.now = start
        self.drive_bus = can.Bus(interface="virtual", channel=ch)
        self.host = can.Bus(interface="virtual", channel=ch)
        self.axis = ODriveAxis(self.drive_bus, 4, odrive_config(**cfg), clock=lambda: self.now)

    def run_until(self, t: float, step: float = 0.0005) -> None:
        while self.now < t - 1e-12:
            self.now = min(t, self.now + step)
            while (m := self.drive_bus.recv(timeout=0)) is not None:
                self.axis.handle(m, self.now)
            self.axis.tick(self.now)

    def send(self, name: str, rtr: bool = False, data: bytes | None = None, **values) -> None:
        self.host.send(frame(name, data=data, rtr=rtr, **values))

    def received(self) -> list[tuple[str, dict[str, float]]]:
        out = []
        while (m := self.host.recv(timeout=0)) is not None:
            name, node, values = PROTO.decode_frame(m.arbitration_id, bytes(m.data),
                                                    m.is_remote_frame)
            assert node == 4 and values is not None
            out.append((name, values))
        return out

    def arm(self) -> None:
        self.send("Set_Controller_Mode", Control_Mode=1, Input_Mode=1)
        self.send("Set_Axis_State", Axis_Requested_State=CLOSED_LOOP_CONTROL)
        self.run_until(self.now + 0.001)
        assert self.axis.axis.state == CLOSED_LOOP_CONTROL

    def close(self) -> None:
        self.drive_bus.shutdown()
        self.host.shutdown()


@pytest.fixture
def clocked():
    made: list[Clocked] = []

    def make(**cfg: object) -> Clocked:
        made.append(Clocked(**cfg))
        return made[-1]
    yield make
    for c in made:
        c.close()
