"""DropOwnEchoes on a bus that hands a sender its own frames back (python-can udp_multicast):
our own echoes go, every other sender's frame stays, even one byte-identical to ours.

The group below delivers each frame to every member, the sender too, through python-can's own
udp_multicast packing, so what crosses it is what crosses the real socket.
"""

from __future__ import annotations

import queue

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from sarcd.host.bus import DropOwnEchoes


class Group:
    def __init__(self) -> None:
        self.members: list[Member] = []


class Member(can.BusABC):
    def __init__(self, group: Group, fail_sends: int = 0) -> None:
        self.group, self.fail_sends = group, fail_sends
        self.q: queue.Queue[bytes] = queue.Queue()
        group.members.append(self)
        super().__init__(channel="239.74.163.2")
        self.channel_info = "fake udp_multicast"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail_sends:  # ENOBUFS: nothing leaves, nothing comes back
            self.fail_sends -= 1
            raise can.CanOperationError("No buffer space available", error_code=105)
        for m in self.group.members:
            m.q.put(pack_message(msg))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            data = self.q.get(timeout=timeout) if timeout else self.q.get_nowait()
        except queue.Empty:
            return None, False
        return unpack_message(data, replace={"timestamp": 0.0}, check=True), False


def frame(data: bytes) -> can.Message:
    return can.Message(arbitration_id=0x181, data=data, is_extended_id=False)


def drain(bus: can.BusABC) -> list[bytes]:
    out = []
    while (m := bus.recv(timeout=0)) is not None:
        out.append(bytes(m.data))
    return out


def test_own_echoes_are_dropped_and_others_kept() -> None:
    g = Group()
    a, b = DropOwnEchoes(Member(g)), DropOwnEchoes(Member(g))
    for k in range(100):  # more than any window of remembered frames
        a.send(frame(bytes([k])))
    assert drain(a) == []
    assert drain(b) == [bytes([k]) for k in range(100)]


def test_a_second_controller_sending_identical_frames_is_seen() -> None:
    g = Group()
    a, b = DropOwnEchoes(Member(g)), DropOwnEchoes(Member(g))
    a.send(frame(b"\x01\x02"))
    b.send(frame(b"\x01\x02"))  # the same frame from another controller
    assert drain(a) == [b"\x01\x02"]  # theirs, whichever order the echo and it arrive in
    b.send(frame(b"\x01\x02"))
    a.send(frame(b"\x01\x02"))
    assert drain(a) == [b"\x01\x02"]


def test_after_a_failed_send_an_identical_foreign_frame_is_still_seen() -> None:
    g = Group()
    a, b = DropOwnEchoes(Member(g, fail_sends=1)), DropOwnEchoes(Member(g))
    with pytest.raises(can.CanOperationError):  # sarcd counts it in send_errors, goes on
        a.send(frame(b"\x07"))
    b.send(frame(b"\x07"))
    assert drain(a) == [b"\x07"]


def test_received_frames_look_like_any_other_bus_s() -> None:
    g = Group()
    a, b = DropOwnEchoes(Member(g)), DropOwnEchoes(Member(g))
    a.send(frame(b"\x01"))
    msg = b.recv(timeout=0)
    assert msg is not None and msg.channel is None  # the tag stays inside the filter
