"""sarcd's DBC: the only place that knows its frame layouts.

``dbc/sarcd.dbc`` is read once into the shift-and-mask codec of ``sarcd.frames.codec``, with
physical values range-checked; ``tests/test_protocol.py`` proves it identical to cantools.
Frame IDs are a function code plus the axis node id in the low 4 bits; the DBC holds node 1,
except for a message it gives node field 0 (Sync): that one frame is for every node.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cache
from pathlib import Path

from sarcd.frames.codec import DBC_DIR, FrameError, MessageLayout, SignalCodec, read_dbc

__all__ = ["DEFAULT_DBC", "MAX_NODE", "NODE_MASK", "STATUS", "TELEMETRY", "FrameError",
           "MessageCodec", "Protocol", "SignalCodec", "native_protocol"]

DEFAULT_DBC = DBC_DIR / "sarcd.dbc"
NODE_BITS = 4
NODE_MASK = (1 << NODE_BITS) - 1
MAX_NODE = NODE_MASK

# The controller's frames, which sarcd sends in every drive profile (sarcd.daemon.telemetry),
# so that a CANopen or ODrive bus carries them too (sarcdump decodes them there).
TELEMETRY = ("ControllerTelemetry", "ControllerEffort")
STATUS = "ControllerStatus"  # the native link's heartbeat; the daemon's in the other profiles


class MessageCodec(MessageLayout):
    """A message of sarcd's DBC: its layout and its ID for any node."""

    def __init__(self, name: str, base_id: int, length: int, signals: list[SignalCodec],
                 comment: str) -> None:
        super().__init__(name, length, signals, checked=True)
        self.base_id = base_id
        self.function = base_id & ~NODE_MASK
        self.every_node = base_id & NODE_MASK == 0  # one frame for all nodes (Sync)
        self.comment = comment

    def frame_id(self, node: int) -> int:
        return self.function if self.every_node else self.function | node


class Protocol:
    """All messages of the DBC, for one axis node id."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC, node_id: int = 1) -> None:
        if not 0 <= node_id <= MAX_NODE:
            raise ValueError(f"node id {node_id} outside 0..{MAX_NODE}")
        self.dbc_path = Path(dbc_path)
        self.db, messages = read_dbc(dbc_path, lambda s: not s.is_float,
                                     "little-endian integer signals")
        self.node_id = node_id
        self.messages: dict[str, MessageCodec] = {
            m.name: MessageCodec(m.name, m.frame_id, m.length, sigs, m.comment or "")
            for m, sigs in messages}
        self.by_function = {c.function: c for c in self.messages.values()}
        self.ids = {name: c.frame_id(node_id) for name, c in self.messages.items()}

    def __getitem__(self, name: str) -> MessageCodec:
        return self.messages[name]

    def identify(self, arbitration_id: int) -> tuple[MessageCodec, int]:
        """The message and node of a frame ID; FrameError("unknown_id") if not in the DBC."""
        codec = self.by_function.get(arbitration_id & ~NODE_MASK)
        if codec is None or arbitration_id > 0x7FF:
            raise FrameError("unknown_id", f"0x{arbitration_id:X} is not in {self.dbc_path.name}")
        return codec, arbitration_id & NODE_MASK

    def decode(self, arbitration_id: int, data: bytes | bytearray) -> tuple[str, int,
                                                                            dict[str, float]]:
        codec, node = self.identify(arbitration_id)
        return codec.name, node, codec.decode(data)

    def encode(self, name: str, values: Mapping[str, float]) -> tuple[int, bytes]:
        codec = self.messages[name]
        return codec.frame_id(self.node_id), codec.encode(values)


@cache
def native_protocol() -> Protocol:
    """The shipped DBC, read once per process (every configuration checks its frame IDs)."""
    return Protocol()
