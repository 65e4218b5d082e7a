"""A PDO's bytes from its mapping: one struct per PDO, built once per (re)configuration.

python-canopen encodes a PDO variable by variable through its object dictionary, which costs
tens of microseconds a frame; the cyclic path on both sides (the emulated drive and the sarcd
link) uses this instead. ``tests/test_cia402_codec.py`` proves it byte-identical to
python-canopen's ``PdoMap`` for the default mappings and for random values.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

from canopen import objectdictionary
from canopen.objectdictionary.datatypes import SIGNED_TYPES

# (bits, signed) -> struct code; PDO entries this codec can carry (byte-aligned integers).
_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
          (32, False): "I", (32, True): "i"}

MAPPING_BITS = 64  # a classical CAN frame


class MappingError(ValueError):
    """A mapping entry that cannot be carried; ``abort`` is the SDO abort code it earns."""

    def __init__(self, abort: int, detail: str) -> None:
        self.abort = abort
        super().__init__(detail)


@dataclass(frozen=True)
class PdoEntry:
    index: int
    subindex: int
    bits: int
    signed: bool


def split_mapping(word: int) -> tuple[int, int, int]:
    """A mapping parameter (index << 16 | subindex << 8 | bits) as its three fields."""
    return word >> 16, (word >> 8) & 0xFF, word & 0xFF


def entries_from_od(od: objectdictionary.ObjectDictionary, words: Sequence[int],
                    receive: bool) -> list[PdoEntry]:
    """The entries of a mapping, checked against the object dictionary as CiA 301 asks:
    the object exists, is PDO-mappable, can be written (RPDO) or read (TPDO), and the
    whole fits a frame."""
    entries = []
    for word in words:
        index, sub, bits = split_mapping(word)
        try:
            obj = od[index]
            if not isinstance(obj, objectdictionary.ODVariable):
                obj = obj[sub]
        except KeyError:
            raise MappingError(0x06020000, f"0x{index:04X}:{sub:02X} does not exist") from None
        usable = obj.writable if receive else obj.readable
        signed = obj.data_type in SIGNED_TYPES
        if not obj.pdo_mappable or not usable or (bits, signed) not in _CODES or \
                bits != len(obj):
            raise MappingError(0x06040041, f"0x{index:04X}:{sub:02X} ({bits} bits) "
                                           "cannot be mapped")
        entries.append(PdoEntry(index, sub, bits, signed))
    if sum(e.bits for e in entries) > MAPPING_BITS:
        raise MappingError(0x06040042, "mapping exceeds 64 bits")
    return entries


class PdoCodec:
    def __init__(self, entries: Sequence[PdoEntry]) -> None:
        self.entries = tuple(entries)
        self._struct = struct.Struct("<" + "".join(_CODES[(e.bits, e.signed)]
                                                   for e in self.entries))
        self.size = self._struct.size
        self.keys = tuple((e.index, e.subindex) for e in self.entries)

    def encode(self, values: Sequence[int]) -> bytes:
        return self._struct.pack(*values)

    def decode(self, data: bytes) -> tuple[int, ...]:
        """Raises ValueError on a frame whose length is not the mapping's."""
        if len(data) != self.size:
            raise ValueError(f"{len(data)} bytes, mapping has {self.size}")
        return self._struct.unpack(data)
