"""Kernel receive filters for python-can's udp_multicast: a classic BPF socket filter.

On SocketCAN the kernel's CAN_RAW filters keep other traffic, and our own frames, from ever
waking the process. udp_multicast has neither: every datagram of the group reaches every
socket of it, the sender's own too, and python-can filters in user space after a ``select``,
a ``recvmsg``, a msgpack unpack and a ``can.Message`` for each. This filter does in the kernel
what ``DropOwnEchoes`` and python-can's ``can_filters`` do after all that:

- drop a datagram that carries this bus's token in its ``channel`` (our own frame, back);
- with receive IDs, drop a frame that is not one of them (the ``can_filters`` that
  ``sarcd.host.bus.open_bus`` builds: standard IDs, mask 0x7FF).

It reads python-can's wire format (``can.interfaces.udp_multicast.utils.pack_message``: a
msgpack map whose keys come in a fixed order). Every offset it relies on is checked first
against the keys' bytes and the datagram's length; a datagram that does not look exactly like
that (another layout, too short, an ID python-can would refuse to unpack) is passed up, where
the user-space checks, which stay, decide. So the filter drops only what those checks would
drop, and saves the work of getting there.
"""

from __future__ import annotations

import ctypes
import os
import socket
from collections.abc import Iterable, Sequence

SO_ATTACH_FILTER = 26  # asm-generic/socket.h; Python's socket module does not export it

# A socket filter on UDP sees the datagram from its UDP header (8 bytes) on.
PAYLOAD = 8
# pack_message's map: {"timestamp": float64, "arbitration_id": int, "is_extended_id": bool,
# "is_remote_frame": bool, "is_error_frame": bool, "channel": str, ...}. The timestamp is
# always a float64 (9 bytes), so the arbitration ID's encoding starts at a fixed offset; the
# fields after it move with that encoding's length (1, 2, 3 or 5 bytes), held in X.
MAP11 = 0x8B
ID_AT = PAYLOAD + 35  # the map header 1, "timestamp" 10, the float64 9, "arbitration_id" 15
KEY_TIMESTAMP = (PAYLOAD + 1, b"\xa9tim")
KEY_ARBITRATION = (PAYLOAD + 20, b"\xaearb")
KEY_ARBITRATION_END = (PAYLOAD + 31, b"n_id")
# From the end of the ID's encoding (X + ID_AT). The three flags take 49 bytes in any order;
# "is_extended_id" is told from "is_error_frame" by its second word.
KEY_EXTENDED = ((0, b"\xaeis_"), (4, b"exte"))
EXTENDED_VALUE = 15
KEY_CHANNEL = ((49, b"\xa7cha"), (53, b"nnel"))
CHANNEL_VALUE = 57
MAX_ID_LENGTH = 5
FALSE, TRUE = 0xC2, 0xC3

# Classic BPF (linux/filter.h).
LD, LDX, ST, JMP, RET = 0x00, 0x01, 0x02, 0x05, 0x06
W, H, B = 0x00, 0x08, 0x10
IMM, ABS, IND, MEM, LEN = 0x00, 0x20, 0x40, 0x60, 0x80
JA, JEQ, JGT, JGE = 0x00, 0x10, 0x20, 0x30
K = 0x00
KEEP, DROP = 0xFFFFFFFF, 0

Insn = tuple[int, int, int, int]
Target = int | str  # a label, or a count of instructions to skip


class _SockFilter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_uint16), ("jt", ctypes.c_uint8), ("jf", ctypes.c_uint8),
                ("k", ctypes.c_uint32)]


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_uint16), ("filter", ctypes.POINTER(_SockFilter))]


class _Program:
    """Instructions with named jump targets, resolved to the relative offsets BPF wants."""

    def __init__(self) -> None:
        self.insns: list[tuple[int, Target, Target, Target]] = []
        self.labels: dict[str, int] = {}

    def label(self, name: str) -> None:
        self.labels[name] = len(self.insns)

    def op(self, code: int, k: Target = 0, jt: Target = 0, jf: Target = 0) -> None:
        self.insns.append((code, jt, jf, k))

    def jump(self, code: int, k: int, jt: Target, jf: Target) -> None:
        """A conditional jump; a target is a label or a count of instructions to skip."""
        self.op(JMP | code | K, k, jt, jf)

    def keep_unless(self, value: int) -> None:
        """Pass the datagram up unless A == value (then go on)."""
        self.jump(JEQ, value, 1, 0)
        self.op(RET | K, KEEP)

    def keep_if(self, value: int) -> None:
        """Pass the datagram up if A == value (else go on)."""
        self.jump(JEQ, value, 0, 1)
        self.op(RET | K, KEEP)

    def goto(self, target: str) -> None:
        self.op(JMP | JA, target)

    def resolve(self) -> list[Insn]:
        out = []
        for i, (code, jt, jf, k) in enumerate(self.insns):
            def rel(target: Target, limit: int = 255, at: int = i) -> int:
                if isinstance(target, int):
                    return target
                off = self.labels[target] - at - 1
                if not 0 <= off <= limit:
                    raise ValueError(f"BPF jump to {target} out of reach ({off})")
                return off
            if code == JMP | JA:
                out.append((code, 0, 0, rel(k, 0xFFFFFFFF)))
            else:
                assert isinstance(k, int)
                out.append((code, rel(jt), rel(jf), k))
        return out


def _word(b: bytes) -> int:
    return int.from_bytes(b, "big")  # BPF loads are in network byte order


def program(token: str, receive_ids: Iterable[int] | None = None) -> list[Insn]:
    """The filter for a bus that tags its frames' ``channel`` with ``token`` (16 to 31 ASCII
    characters) and takes only ``receive_ids`` (standard IDs; None: every ID)."""
    raw = token.encode("ascii")
    if not 16 <= len(raw) < 32:
        raise ValueError(f"token {token!r}: 16 to 31 ASCII characters (a msgpack fixstr)")
    ids = None if receive_ids is None else sorted(set(receive_ids))
    if ids is not None and any(not 0 <= i <= 0x7FF for i in ids):
        raise ValueError(f"receive IDs {ids}: standard 11-bit IDs only")
    p = _Program()
    # Every "pass it up" is a return right beside its test, so no jump grows with the number
    # of IDs (BPF jumps go forward only, at most 255 instructions for a conditional one).
    # Long enough for every load below: a load past the end would end the program with 0,
    # which drops the datagram.
    p.op(LD | W | LEN)
    p.jump(JGE, ID_AT + MAX_ID_LENGTH + CHANNEL_VALUE + 1 + len(raw), 1, 0)
    p.op(RET | K, KEEP)
    # The map header and the keys before the ID, which fix every offset up to it.
    p.op(LD | B | ABS, PAYLOAD)
    p.keep_unless(MAP11)
    for at, key in (KEY_TIMESTAMP, KEY_ARBITRATION, KEY_ARBITRATION_END):
        p.op(LD | W | ABS, at)
        p.keep_unless(_word(key))
    # The ID into M[0], its encoding's length into X.
    p.op(LD | B | ABS, ID_AT)
    p.jump(JGE, 0x80, 0, "fixint")
    p.jump(JEQ, 0xCC, "uint8", 0)
    p.jump(JEQ, 0xCD, "uint16", 0)
    p.keep_unless(0xCE)
    for name, size, length in (("uint32", W, 5), ("uint16", H, 3), ("uint8", B, 2)):
        p.label(name)
        p.op(LD | size | ABS, ID_AT + 1)
        p.op(ST, 0)
        p.op(LDX | IMM, length)
        p.goto("fields")
    p.label("fixint")
    p.op(ST, 0)
    p.op(LDX | IMM, 1)
    p.label("fields")
    # The keys after the ID, at X + ID_AT + n.
    for at, key in (*KEY_EXTENDED, *KEY_CHANNEL):
        p.op(LD | W | IND, ID_AT + at)
        p.keep_unless(_word(key))
    # Our own frame: the channel is a fixstr holding the whole token.
    at = ID_AT + CHANNEL_VALUE
    p.op(LD | B | IND, at)
    p.jump(JEQ, 0xA0 | len(raw), 0, "stranger")
    for off in range(0, len(raw), 4):
        chunk = raw[off:off + 4]
        parts = [(0, chunk)] if len(chunk) != 3 else [(0, chunk[:2]), (2, chunk[2:])]
        for part_at, part in parts:
            size = {1: B, 2: H, 4: W}[len(part)]
            p.op(LD | size | IND, at + 1 + off + part_at)
            p.jump(JEQ, _word(part), 0, "stranger")
    p.op(RET | K, DROP)
    p.label("stranger")
    if ids is not None:
        # python-can's filter {can_id, mask 0x7FF, extended False}: a standard frame with one
        # of our IDs passes, an extended one does not; a flag that is not a bool, or a
        # standard ID over 0x7FF (python-can refuses to unpack it), goes up.
        p.op(LD | B | IND, ID_AT + EXTENDED_VALUE)
        p.jump(JEQ, FALSE, "standard", 0)
        p.jump(JEQ, TRUE, 0, "keep-flag")
        p.op(RET | K, DROP)
        p.label("keep-flag")
        p.op(RET | K, KEEP)
        p.label("standard")
        p.op(LD | MEM, 0)
        p.jump(JGT, 0x7FF, 0, 1)
        p.op(RET | K, KEEP)
        for i in ids:
            p.keep_if(i)
        p.op(RET | K, DROP)
    p.op(RET | K, KEEP)
    return p.resolve()


def attach(fd: int, insns: Sequence[Insn]) -> None:
    """Attach ``insns`` to the socket ``fd`` (SO_ATTACH_FILTER; the kernel checks and copies
    the program). Raises OSError if the kernel refuses it."""
    arr = (_SockFilter * len(insns))(*(_SockFilter(code, jt, jf, k)
                                        for code, jt, jf, k in insns))
    prog = _SockFprog(len(insns), arr)
    # A duplicate of the descriptor: closing it leaves the bus's socket open.
    with socket.socket(fileno=os.dup(fd)) as s:
        s.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, bytes(prog))
