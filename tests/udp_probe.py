"""What the kernel hands a udp_multicast socket of ours, with its receive filter, and what
``recv`` then returns: frames from python-can's own UdpMulticastBus (a sender not ours), raw
msgpack datagrams in layouts python-can does not write, and our own frames back.

    python -m tests.udp_probe     (root; runs itself inside ``unshare -n``)

Prints one JSON object. test_udp_filter.py runs it. Each read goes on until a last frame on
one of our IDs (the sentinel) has arrived, so nothing waits on a guessed delay.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import sys
import time

import can
import msgpack
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from sarcd.config import BusConfig
from sarcd.host.bus import open_bus
from sarcd.rehearsal import rig

RECEIVE_IDS = [0x005, 0x0C1, 0x181]  # one of each msgpack width our IDs take: 1, 2, 3 bytes
# (ID, extended) from python-can's sender, in order.
FOREIGN = [(0x005, False), (0x006, False), (0x0C1, False), (0x0C2, False), (0x181, False),
           (0x182, False), (0x181, True), (0x1ABCDE, True), (0x7FF, False)]
SENTINEL = "end"  # the channel of the last frame of each round, on ID 0x181
PORT = 43113  # python-can UdpMulticastBus's default, which open_bus leaves as it is
READ_TIMEOUT_S = 10.0  # only a stalled machine takes more than microseconds


def describe(data: bytes) -> list:
    try:
        m = unpack_message(data, check=True)
    except Exception:  # not python-can's format, or a frame it refuses: what the test sent raw
        return ["raw", data.hex()]
    return [m.arbitration_id, m.is_extended_id, m.channel]


def datagrams(fd: int) -> list[list]:
    """Every datagram the kernel queued for the socket ``fd``, up to the sentinel, described."""
    out: list[list] = []
    with socket.socket(fileno=os.dup(fd)) as sock:
        sock.settimeout(READ_TIMEOUT_S)
        while not out or out[-1][-1] != SENTINEL:
            out.append(describe(sock.recv(4096)))
    return out


def frame(arbitration_id: int, **fields: object) -> dict:
    return {"timestamp": 0.0, "arbitration_id": arbitration_id, "is_extended_id": False,
            "is_remote_frame": False, "is_error_frame": False, "channel": None, "dlc": 0,
            "data": b"", "is_fd": False, "bitrate_switch": False,
            "error_state_indicator": False, **fields}


def other_layouts() -> list[bytes]:
    """Frames python-can unpacks but does not write, which the filter must not read by its
    offsets: for ID 0x183 (not ours) an integer timestamp (every field moves) and the keys in
    reverse order; a standard error frame on ID 0x181 (ours) whose flags come error first
    (its key starts as "is_extended_id" does; the flags take the same bytes in any order)."""
    base = frame(0x183)
    error_first = frame(0x181, is_error_frame=True)
    flags = ("is_error_frame", "is_remote_frame", "is_extended_id")
    error_first = {k: error_first[k] for k in ("timestamp", "arbitration_id", *flags)} | \
        {k: v for k, v in error_first.items() if k not in flags}
    return [msgpack.packb({**base, "timestamp": 7}, use_bin_type=True),
            msgpack.packb(dict(reversed(list(base.items()))), use_bin_type=True),
            msgpack.packb(error_first, use_bin_type=True)]


def not_python_can_s() -> list[bytes]:
    """Datagrams python-can would refuse, which the kernel must still pass up (for python-can
    to refuse, as without the filter): python-can's frame for ID 0x183 with one byte changed
    in each place the filter checks before it trusts an offset; the ID as a float32; the flag
    not a bool; the frame cut short; something that is not msgpack."""
    f = pack_message(can.Message(arbitration_id=0x183, is_extended_id=False))
    at_id = f.index(b"\xae" b"arbitration_id") + 15
    places = [0, f.index(b"timestamp"), at_id - 15, at_id - 4, f.index(b"is_extended_id") - 1,
              f.index(b"is_extended_id") + 4, f.index(b"channel"), f.index(b"channel") + 4]
    flipped = [f[:i] + bytes([f[i] ^ 0x20]) + f[i + 1:] for i in places]
    flag_at = f.index(b"is_extended_id") + 14
    # An ID of a type the filter does not read, as wide as a uint32 (so every key after it is
    # where it would be): a float32 of 0x183, and one whose bits are 0x183.
    return [*flipped, f.replace(b"\xcd\x01\x83", b"\xca" + struct.pack(">f", 0x183)),
            f.replace(b"\xcd\x01\x83", b"\xca\x00\x00\x01\x83"),
            f[:flag_at] + b"\xc0" + f[flag_at + 1:], f[:60], b"\x8b", b"not msgpack"]


def probe() -> dict:
    cfg = BusConfig(interface="udp_multicast", channel=rig.UDP_GROUP)
    ours = open_bus(cfg, RECEIVE_IDS)
    unfiltered = open_bus(cfg)
    foreign = can.Bus(interface="udp_multicast", channel=rig.UDP_GROUP)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    end = can.Message(arbitration_id=0x181, data=b"\xff", channel=SENTINEL,
                      is_extended_id=False)
    # Strangers whose channel is nearly our token: another last character, another first one,
    # one character more in front (the same tail), one more behind (the same head).
    t = ours.token
    near = [t[:-1] + ("0" if t[-1] != "0" else "1"), ("x" if t[0] != "x" else "y") + t[1:],
            "x" + t, t + "x"]
    try:
        for i, ext in FOREIGN:
            foreign.send(can.Message(arbitration_id=i, is_extended_id=ext, data=b"\x01"))
        for channel in near:
            foreign.send(can.Message(arbitration_id=0x181, data=b"\x02", channel=channel,
                                     is_extended_id=False))
        # A standard ID over 0x7FF (python-can sends it; it refuses it on the way in).
        foreign.send(can.Message(arbitration_id=0x981, is_extended_id=False))
        for d in other_layouts() + not_python_can_s():
            raw.sendto(d, (rig.UDP_GROUP, PORT))
        ours.send(can.Message(arbitration_id=0x181, data=b"\x03", is_extended_id=False))
        ours.send(can.Message(arbitration_id=0x0C1, data=b"\x03", is_extended_id=False))
        foreign.send(end)
        at_socket = {name: datagrams(fd) for name, fd in
                     (("ours", ours.inner.fileno()), ("unfiltered", unfiltered.inner.fileno()),
                      ("foreign", foreign.fileno()))}
        # Again, read as sarcd reads, through recv: what python-can can unpack only.
        for i, ext in FOREIGN:
            foreign.send(can.Message(arbitration_id=i, is_extended_id=ext, data=b"\x01"))
        for d in other_layouts():
            raw.sendto(d, (rig.UDP_GROUP, PORT))
        ours.send(can.Message(arbitration_id=0x181, data=b"\x03", is_extended_id=False))
        foreign.send(end)
        got: list[list] = []
        deadline = time.monotonic() + READ_TIMEOUT_S
        while not got or got[-1][2] != "ff":  # recv names no channel: the sentinel's data
            # recv(timeout) gives up early on a frame its filters refuse: ask again.
            m = ours.recv(timeout=max(0.0, deadline - time.monotonic()))
            if m is None and time.monotonic() >= deadline:
                raise TimeoutError("the sentinel never came through recv")
            if m is not None:
                got.append([m.arbitration_id, m.is_error_frame, bytes(m.data).hex()])
        return {"token": ours.token, "near": near,
                "kernel_filtered": [ours.kernel_filtered, unfiltered.kernel_filtered],
                "at_socket": at_socket, "recv": got}
    finally:
        raw.close()
        for b in (ours, unfiltered, foreign):
            b.shutdown()


def main() -> int:
    if os.environ.get(rig.INSIDE_ENV) != "1":
        cmd = rig.in_private_namespace([sys.executable, "-m", "tests.udp_probe"])
        return os.spawnvpe(os.P_WAIT, cmd[0], cmd, {**os.environ, rig.INSIDE_ENV: "1"})
    rig.prepare_private_namespace()
    print(json.dumps(probe()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
