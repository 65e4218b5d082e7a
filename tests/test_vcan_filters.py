"""On real SocketCAN the receive filters are the kernel's: junk never leaves the socket.

Frames are read with the interface's own ``_recv_internal``, beneath python-can's user-space
filter check, so a frame that comes out there is one the kernel let through.
"""

from __future__ import annotations

import random

import can
import pytest

from drive_emulator.node import receive_ids as drive_receive_ids
from sarcd.config import BusConfig
from sarcd.daemon import DaemonConfig
from sarcd.daemon.settings import AxisConfig, link_frames
from sarcd.frames.native import NODE_MASK, Protocol
from sarcd.host.bus import open_bus
from sarcd.link.base import receive_ids
from sarcd.rehearsal import rig

pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not rig.have_vcan(), reason="no SocketCAN vcan0 here (the vcan "
                                                             "guest has)")]
PROTO = Protocol()
VCAN0 = BusConfig(interface="socketcan", channel="vcan0")


def kernel_passed(bus: can.BusABC, sender: can.BusABC, ids: list[int]) -> list[int]:
    """Send 300 junk frames and one frame on each of ``ids``, shuffled; what reaches ``bus``."""
    theirs = [i for i in range(0x800) if i & ~NODE_MASK not in PROTO.by_function]
    rng = random.Random(13)
    frames = [rng.choice(theirs) for _ in range(300)] + list(ids)
    rng.shuffle(frames)
    for can_id in frames:
        sender.send(can.Message(arbitration_id=can_id, data=bytes(rng.randint(0, 8)),
                                is_extended_id=False))
    got = []
    while (msg := bus._recv_internal(0.5)[0]) is not None:
        got.append(msg.arbitration_id)
    return got


@pytest.mark.parametrize("side", ["sarcd", "drive-emulator"])
def test_only_our_frames_pass_the_kernel(side: str) -> None:
    if side == "sarcd":
        cfg = DaemonConfig(bus=VCAN0, axes=(AxisConfig(node_id=1), AxisConfig(node_id=2)))
        ids = receive_ids(link_frames(cfg))  # as sarcd.cli.daemon opens its bus
    else:
        ids = drive_receive_ids(PROTO, [1, 2])  # as drive_emulator.cli opens its bus
    bus = open_bus(VCAN0, ids)
    sender = can.Bus(interface="socketcan", channel="vcan0")
    try:
        got = kernel_passed(bus, sender, ids)
    finally:
        bus.shutdown()
        sender.shutdown()
    assert sorted(got) == sorted(ids)
