"""The DBC-backed codec: the only place that knows frame layouts.

``dbc/sarcd.dbc`` is read once with cantools; from its signal definitions a shift-and-mask codec
is derived (cantools' own encode/decode costs tens of microseconds a frame, too much at 1 kHz).
``tests/test_protocol.py`` proves the two identical. Frame IDs are a function code plus the axis
node id in the low 4 bits; the DBC holds node 1, except for a message it gives node field 0
(Sync): that one frame is for every node.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import cantools

DEFAULT_DBC = Path(__file__).resolve().parent.parent / "dbc" / "sarcd.dbc"
NODE_BITS = 4
NODE_MASK = (1 << NODE_BITS) - 1
MAX_NODE = NODE_MASK


class FrameError(ValueError):
    """A frame that cannot be used; ``kind`` names the counter it belongs in."""

    def __init__(self, kind: str, detail: str) -> None:
        self.kind = kind
        super().__init__(f"{kind}: {detail}")


@dataclass(frozen=True)
class SignalCodec:
    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None
    unit: str
    choices: Mapping[int, str]
    integer: bool  # scale and offset are integers: decode gives an int, as cantools does

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1


class MessageCodec:
    def __init__(self, name: str, base_id: int, length: int, signals: list[SignalCodec],
                 comment: str) -> None:
        self.name = name
        self.base_id = base_id
        self.function = base_id & ~NODE_MASK
        self.every_node = base_id & NODE_MASK == 0  # one frame for all nodes (Sync)
        self.length = length
        self.signals = signals
        self.comment = comment
        self.by_name = {s.name: s for s in signals}

    def frame_id(self, node: int) -> int:
        return self.function if self.every_node else self.function | node

    def encode(self, values: Mapping[str, float]) -> bytes:
        """Pack physical values; every signal must be given, finite and in its DBC range."""
        word = 0
        for s in self.signals:
            try:
                v = values[s.name]
            except KeyError:
                raise FrameError("encode", f"{self.name}.{s.name} missing") from None
            if not math.isfinite(v):
                raise FrameError("encode", f"{self.name}.{s.name} is not finite: {v}")
            if (s.minimum is not None and v < s.minimum) or (
                    s.maximum is not None and v > s.maximum):
                raise FrameError("encode", f"{self.name}.{s.name}={v} outside "
                                           f"[{s.minimum}, {s.maximum}]")
            raw = round((v - s.offset) / s.scale)
            if not s.raw_min <= raw <= s.raw_max:
                raise FrameError("encode", f"{self.name}.{s.name}={v} does not fit "
                                           f"{s.length} bits")
            word |= (raw & ((1 << s.length) - 1)) << s.start
        return word.to_bytes(self.length, "little")

    def decode(self, data: bytes | bytearray) -> dict[str, float]:
        """Unpack; a wrong length or a value outside its DBC range raises FrameError."""
        if len(data) != self.length:
            raise FrameError("wrong_length", f"{self.name} has {len(data)} bytes, "
                                             f"DBC says {self.length}")
        word = int.from_bytes(data, "little")
        out: dict[str, float] = {}
        for s in self.signals:
            raw = (word >> s.start) & ((1 << s.length) - 1)
            if s.signed and raw >> (s.length - 1):
                raw -= 1 << s.length
            v = raw * s.scale + s.offset if not s.integer else int(raw * s.scale + s.offset)
            if (s.minimum is not None and v < s.minimum - 1e-9) or (
                    s.maximum is not None and v > s.maximum + 1e-9):
                raise FrameError("out_of_range", f"{self.name}.{s.name}={v} outside "
                                                 f"[{s.minimum}, {s.maximum}]")
            out[s.name] = v
        return out


class Protocol:
    """All messages of the DBC, for one axis node id."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC, node_id: int = 1) -> None:
        if not 0 <= node_id <= MAX_NODE:
            raise ValueError(f"node id {node_id} outside 0..{MAX_NODE}")
        self.dbc_path = Path(dbc_path)
        self.db = cantools.database.load_file(str(dbc_path))
        self.node_id = node_id
        self.messages: dict[str, MessageCodec] = {}
        for m in self.db.messages:
            sigs = []
            for s in m.signals:
                if s.byte_order != "little_endian" or s.is_float or s.is_multiplexer:
                    raise ValueError(f"{dbc_path}: {m.name}.{s.name}: only little-endian "
                                     "integer signals are supported")
                integer = float(s.scale).is_integer() and float(s.offset).is_integer()
                sigs.append(SignalCodec(s.name, s.start, s.length, s.is_signed, s.scale,
                                        s.offset, s.minimum, s.maximum, s.unit or "",
                                        {int(k): str(v) for k, v in (s.choices or {}).items()},
                                        integer))
            self.messages[m.name] = MessageCodec(m.name, m.frame_id, m.length, sigs,
                                                 m.comment or "")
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
