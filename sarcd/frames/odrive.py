"""The ODrive CAN Simple codec, derived from ``dbc/odrive-cansimple.dbc``.

The DBC holds node 0's messages; node N's frame ID is that ID + (N << 5) (``node_id << 5 |
cmd_id``). The codec is ``sarcd.frames.codec``'s, as for sarcd's own DBC;
``tests/test_odrive_protocol.py`` proves it identical to cantools. Unlike the native DBC, most
signals here are IEEE-754 float32, and values are not range-checked: the firmware takes any
float. Set_Input_Pos's feed-forwards are int16 in steps of 0.001, rounded to the step.
"""

from __future__ import annotations

from functools import cache, cached_property
from pathlib import Path
from typing import TYPE_CHECKING

from sarcd.frames.codec import DBC_DIR, FrameError, MessageLayout, SignalCodec, read_dbc

if TYPE_CHECKING:
    from cantools.database.can import Signal

DBC_PATH = DBC_DIR / "odrive-cansimple.dbc"
CMD_BITS = 5
CMD_MASK = (1 << CMD_BITS) - 1
MAX_NODE = 0x3F


class Message(MessageLayout):
    """A message of the ODrive DBC: its layout and its command ID (the ID's low 5 bits)."""

    def __init__(self, name: str, cmd: int, length: int, signals: list[SignalCodec]) -> None:
        super().__init__(name, length, signals, checked=False)
        self.cmd = cmd


def _supported(s: Signal) -> bool:
    return s.length == 32 and s.scale == 1 and s.offset == 0 if s.is_float else True


class ODriveProtocol:
    """Every message of the ODrive DBC, by name and by command ID, for any node."""

    def __init__(self, dbc_path: str | Path = DBC_PATH) -> None:
        self.dbc_path = Path(dbc_path)
        self.db, messages = read_dbc(dbc_path, _supported,
                                     "little-endian unscaled float32 and integer signals")
        self.messages: dict[str, Message] = {}
        for m, sigs in messages:
            if m.frame_id > CMD_MASK:
                raise ValueError(f"{dbc_path}: {m.name} is not a node-0 ID (0x{m.frame_id:X})")
            self.messages[m.name] = Message(m.name, m.frame_id, m.length, sigs)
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

    def identify(self, arbitration_id: int) -> tuple[Message, int]:
        """The message and node of a frame ID; FrameError("unknown_id") if not in the DBC."""
        node, cmd = self.split(arbitration_id)
        m = self.by_cmd.get(cmd)
        if m is None or arbitration_id > 0x7FF:
            raise FrameError("unknown_id", f"0x{arbitration_id:X} is not in "
                                                 f"{self.dbc_path.name}")
        return m, node

    def decode_frame(self, arbitration_id: int, data: bytes | bytearray,
                     is_remote: bool = False) -> tuple[str, int, dict[str, float] | None]:
        """(message, node, values) of a frame; values is None for a request (an RTR frame).
        Unknown command IDs and wrong lengths raise FrameError."""
        m, node = self.identify(arbitration_id)
        return m.name, node, None if is_remote else m.decode(data)

    def choice(self, message: str, signal: str, value: int) -> str:
        """The value-table name of an enumerated value, or the number if it has none."""
        for s in self.messages[message].signals:
            if s.name == signal:
                return s.choices.get(value, str(value))
        raise KeyError(f"{message}.{signal}")

    @cached_property
    def error_table(self) -> dict[int, str]:
        """Heartbeat.Axis_Error's value table (ODrive.Error): bit value -> name, 0 "NONE".
        KeyError if the DBC has none."""
        heartbeat = self.messages["Heartbeat"].signals if "Heartbeat" in self.messages else []
        table = next((s.choices for s in heartbeat if s.name == "Axis_Error"), None)
        if not table or 0 not in table:
            raise KeyError(f"{self.dbc_path}: no ODrive.Error value table on "
                           "Heartbeat.Axis_Error (NONE at 0)")
        return dict(table)

    def error_names(self, bits: int) -> str:
        """Axis error bits by their ODrive.Error names, "A|B", or "NONE"."""
        table = self.error_table
        if bits == 0:
            return table[0]
        names = [table.get(1 << b, f"0x{1 << b:X}") for b in range(bits.bit_length())
                 if bits >> b & 1]
        return "|".join(names)


@cache
def odrive_protocol() -> ODriveProtocol:
    """The shipped DBC, read once per process."""
    return ODriveProtocol()
