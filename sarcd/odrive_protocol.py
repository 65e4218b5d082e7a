"""The ODrive CAN Simple codec, derived from ``dbc/odrive-cansimple.dbc``.

The DBC holds node 0's messages; node N's frame ID is that ID + (N << 5) (``node_id << 5 |
cmd_id``). As in ``sarcd.protocol``, cantools reads the DBC once and a shift-and-mask codec is
derived from it, because cantools' own encode/decode is too slow for every frame at 1 kHz;
``tests/test_odrive_protocol.py`` proves the two identical. Unlike the native DBC, most signals
here are IEEE-754 float32, and values are not range-checked: the firmware takes any float.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import cantools

DBC_PATH = Path(__file__).resolve().parent.parent / "dbc" / "odrive-cansimple.dbc"
CMD_BITS = 5
CMD_MASK = (1 << CMD_BITS) - 1
MAX_NODE = 0x3F

_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")


class ODriveFrameError(ValueError):
    """A frame that cannot be used; ``kind`` names the counter it belongs in."""

    def __init__(self, kind: str, detail: str) -> None:
        self.kind = kind
        super().__init__(f"{kind}: {detail}")


@dataclass(frozen=True)
class Signal:
    name: str
    start: int
    length: int
    is_float: bool
    choices: Mapping[int, str]


@dataclass(frozen=True)
class Message:
    name: str
    cmd: int
    length: int
    signals: tuple[Signal, ...]

    def encode(self, values: Mapping[str, float]) -> bytes:
        """Pack every signal (all must be given); integers must fit their bits."""
        word = 0
        for s in self.signals:
            try:
                v = values[s.name]
            except KeyError:
                raise ODriveFrameError("encode", f"{self.name}.{s.name} missing") from None
            if s.is_float:
                raw = _U32.unpack(_F32.pack(v))[0]
            else:
                raw = int(v)
                if raw != v or not 0 <= raw < 1 << s.length:
                    raise ODriveFrameError("encode", f"{self.name}.{s.name}={v} does not fit "
                                                     f"{s.length} unsigned bits")
            word |= raw << s.start
        return word.to_bytes(self.length, "little")

    def decode(self, data: bytes | bytearray) -> dict[str, float]:
        """Unpack; a wrong length raises ODriveFrameError("wrong_length")."""
        if len(data) != self.length:
            raise ODriveFrameError("wrong_length", f"{self.name} has {len(data)} bytes, "
                                                   f"DBC says {self.length}")
        word = int.from_bytes(data, "little")
        out: dict[str, float] = {}
        for s in self.signals:
            raw = (word >> s.start) & ((1 << s.length) - 1)
            out[s.name] = _F32.unpack(_U32.pack(raw))[0] if s.is_float else raw
        return out


class ODriveProtocol:
    """Every message of the ODrive DBC, by name and by command ID, for any node."""

    def __init__(self, dbc_path: str | Path = DBC_PATH) -> None:
        self.dbc_path = Path(dbc_path)
        self.db = cantools.database.load_file(str(dbc_path))
        self.messages: dict[str, Message] = {}
        for m in self.db.messages:
            if m.frame_id > CMD_MASK:
                raise ValueError(f"{dbc_path}: {m.name} is not a node-0 ID (0x{m.frame_id:X})")
            sigs = []
            for s in m.signals:
                if s.byte_order != "little_endian" or s.scale != 1 or s.offset != 0 or (
                        s.is_float and s.length != 32) or (not s.is_float and s.is_signed):
                    raise ValueError(f"{dbc_path}: {m.name}.{s.name}: only little-endian "
                                     "float32 and unscaled unsigned signals are supported")
                sigs.append(Signal(s.name, s.start, s.length, s.is_float,
                                   {int(k): str(v) for k, v in (s.choices or {}).items()}))
            self.messages[m.name] = Message(m.name, m.frame_id, m.length, tuple(sigs))
        self.by_cmd = {m.cmd: m for m in self.messages.values()}
        self.cmd = {name: m.cmd for name, m in self.messages.items()}

    def __getitem__(self, name: str) -> Message:
        return self.messages[name]

    def frame_id(self, name: str, node: int) -> int:
        if not 0 <= node <= MAX_NODE:
            raise ValueError(f"ODrive node id {node} outside 0..{MAX_NODE}")
        return node << CMD_BITS | self.messages[name].cmd

    @staticmethod
    def split(arbitration_id: int) -> tuple[int, int]:
        """(node, cmd) of a frame ID."""
        return arbitration_id >> CMD_BITS, arbitration_id & CMD_MASK

    def decode_frame(self, arbitration_id: int, data: bytes | bytearray,
                     is_remote: bool = False) -> tuple[str, int, dict[str, float] | None]:
        """(message, node, values) of a frame, for inspection (sarcdump); values is None for a
        request (an RTR frame). Unknown command IDs and wrong lengths raise ODriveFrameError."""
        node, cmd = self.split(arbitration_id)
        m = self.by_cmd.get(cmd)
        if m is None or arbitration_id > 0x7FF:
            raise ODriveFrameError("unknown_id", f"0x{arbitration_id:X} is not in "
                                                 f"{self.dbc_path.name}")
        return m.name, node, None if is_remote else m.decode(data)

    def choice(self, message: str, signal: str, value: int) -> str:
        """The value-table name of an enumerated value, or the number if it has none."""
        for s in self.messages[message].signals:
            if s.name == signal:
                return s.choices.get(value, str(value))
        raise KeyError(f"{message}.{signal}")

    def error_names(self, bits: int) -> str:
        """Axis error bits by their ODrive.Error names, "A|B", or "NONE"."""
        table = next(s.choices for s in self.messages["Heartbeat"].signals
                     if s.name == "Axis_Error")
        if bits == 0:
            return table[0]
        names = [table.get(1 << b, f"0x{1 << b:X}") for b in range(32) if bits >> b & 1]
        return "|".join(names)


@cache
def odrive_protocol() -> ODriveProtocol:
    """The shipped DBC, read once per process."""
    return ODriveProtocol()


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)
