"""The codec scaffolding of every DBC we speak (``sarcd.frames.native``, ``sarcd.frames.odrive``).

cantools reads a DBC once; from its signal definitions a shift-and-mask codec is derived,
because cantools' own encode/decode costs tens of microseconds a frame, too much at 1 kHz.
Each protocol keeps its own frame-ID scheme and says which signals it supports, and whether
values are range-checked (``checked``: sarcd's DBC) or taken as the firmware takes them (an
unscaled integer must be exact, a scaled one is rounded to its step, a float32 is passed as it
is: ODrive's).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import cantools
from cantools.database.can import Message, Signal

# Where the frames are defined: the DBC files (and the CANopen EDS) at the top of the tree.
DBC_DIR = Path(__file__).resolve().parents[2] / "dbc"

_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")


class FrameError(ValueError):
    """A frame that cannot be used; ``kind`` names the counter it belongs in."""

    def __init__(self, kind: str, detail: str) -> None:
        self.kind, self.detail = kind, detail
        super().__init__(f"{kind}: {detail}")


@dataclass(frozen=True)
class SignalCodec:
    name: str
    start: int
    length: int
    signed: bool
    is_float: bool  # IEEE-754 float32, unscaled
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None
    unit: str
    choices: Mapping[int, str]
    integer: bool  # scale and offset are integers: decode gives an int, as cantools does

    @classmethod
    def of(cls, s: Signal) -> SignalCodec:
        return cls(s.name, s.start, s.length, s.is_signed, s.is_float, s.scale, s.offset,
                   s.minimum, s.maximum, s.unit or "",
                   {int(k): str(v) for k, v in (s.choices or {}).items()},
                   float(s.scale).is_integer() and float(s.offset).is_integer())

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1


class MessageLayout:
    """One message's layout: pack and unpack its little-endian signals."""

    def __init__(self, name: str, length: int, signals: list[SignalCodec],
                 checked: bool) -> None:
        self.name = name
        self.length = length
        self.signals = signals
        self.checked = checked
        self.by_name = {s.name: s for s in signals}
        # The bounds and masks as plain tuples, worked out once: encode and decode run for
        # every frame, and property lookups and shifts per signal were most of their cost.
        self._encoding = [(s, s.name, s.start, s.mask, s.raw_min, s.raw_max, s.is_float,
                       s.scale, s.offset,
                       -math.inf if s.minimum is None else s.minimum,
                       math.inf if s.maximum is None else s.maximum) for s in signals]
        self._decoding = [(s.name, s.start, s.mask, s.is_float,
                         1 << (s.length - 1) if s.signed else 0, 1 << s.length,
                         s.scale, s.offset, s.integer,
                         -math.inf if s.minimum is None else s.minimum - 1e-9,
                         math.inf if s.maximum is None else s.maximum + 1e-9, s)
                        for s in signals]

    def encode(self, values: Mapping[str, float]) -> bytes:
        """Pack physical values; every signal must be given. ``checked``: finite and in their
        DBC range; otherwise an unscaled integer must be exact, a scaled one is rounded to its
        step."""
        word = 0
        checked = self.checked
        for s, name, start, mask, raw_min, raw_max, is_float, scale, offset, lo, hi \
                in self._encoding:
            try:
                v = values[name]
            except KeyError:
                raise FrameError("encode", f"{self.name}.{name} missing") from None
            if is_float:
                word |= _U32.unpack(_F32.pack(v))[0] << start
                continue
            if not checked and scale == 1 and offset == 0:
                raw = int(v)
                if raw != v:
                    raise FrameError("encode", f"{self.name}.{name}={v} is not an integer")
            else:  # checked, or a scaled integer (ODrive's feed-forwards): the nearest step
                if not math.isfinite(v):
                    raise FrameError("encode", f"{self.name}.{name} is not finite: {v}")
                if checked and not lo <= v <= hi:
                    raise FrameError("encode", f"{self.name}.{name}={v} outside "
                                               f"[{s.minimum}, {s.maximum}]")
                raw = round((v - offset) / scale)
            if not raw_min <= raw <= raw_max:
                raise FrameError("encode", f"{self.name}.{name}={v} does not fit "
                                           f"{s.length} {'signed' if s.signed else 'unsigned'}"
                                           " bits")
            word |= (raw & mask) << start
        return word.to_bytes(self.length, "little")

    def decode(self, data: bytes | bytearray) -> dict[str, float]:
        """Unpack; a wrong length raises FrameError, and so does, ``checked``, a value outside
        its DBC range."""
        if len(data) != self.length:
            raise FrameError("wrong_length", f"{self.name} has {len(data)} bytes, "
                                             f"DBC says {self.length}")
        word = int.from_bytes(data, "little")
        checked = self.checked
        out: dict[str, float] = {}
        for name, start, mask, is_float, sign_bit, span, scale, offset, integer, lo, hi, s \
                in self._decoding:
            raw = (word >> start) & mask
            if is_float:
                out[name] = _F32.unpack(_U32.pack(raw))[0]
                continue
            if raw & sign_bit:
                raw -= span
            v = raw * scale + offset if not integer else int(raw * scale + offset)
            if checked and not lo <= v <= hi:
                raise FrameError("out_of_range", f"{self.name}.{name}={v} outside "
                                                 f"[{s.minimum}, {s.maximum}]")
            out[name] = v
        return out


def read_dbc(path: str | Path, supported: Callable[[Signal], bool],
             what: str) -> tuple[cantools.database.Database,
                                 list[tuple[Message, list[SignalCodec]]]]:
    """The DBC and each message's signal codecs; a signal ``supported`` refuses is a
    ValueError naming it and saying ``what`` is supported."""
    db = cantools.database.load_file(str(path))
    out = []
    for m in db.messages:
        for s in m.signals:
            if s.byte_order != "little_endian" or s.is_multiplexer or not supported(s):
                raise ValueError(f"{path}: {m.name}.{s.name}: only {what} are supported")
        out.append((m, [SignalCodec.of(s) for s in m.signals]))
    return db, out
