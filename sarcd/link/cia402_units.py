"""CiA 402 SI units: what one raw step of position actual (0x6064) and velocity actual (0x606C)
is, from the drive's SI unit position (0x60A8) and SI unit velocity (0x60A9).

Each is a UNSIGNED32: a signed power of ten in bits 31..24, the numerator's unit code in
23..16, the denominator's in 15..8, bits 7..0 zero (CiA 402-2; 0x00B44700 is rpm, 0xFDB44700
is 0.001 rpm, 0xFF410000 is 0.1 degree). Only the angle and time codes a rotary axis is given
in are decoded; any other value is refused by name, since taking it for increments would put the
feedback off by an unknown factor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

ANGLES = {0x10: ("rad", 1.0), 0x41: ("deg", math.pi / 180.0), 0xB4: ("rev", 2.0 * math.pi)}
TIMES = {0x03: ("s", 1.0), 0x47: ("min", 60.0)}
PREFIX_RANGE = range(-9, 4)  # nano .. kilo: anything else is no drive's unit


class UnitError(ValueError):
    """An SI unit value sarcd cannot convert from."""


@dataclass(frozen=True)
class Unit:
    scale: float  # rad (position) or rad/s (velocity) per raw step
    text: str  # e.g. "0.001 rev/min"

    def __str__(self) -> str:
        return self.text


def _fields(value: int) -> tuple[int, int, int, int]:
    if not 0 <= value <= 0xFFFFFFFF:
        raise UnitError(f"0x{value:X} is not an UNSIGNED32")
    prefix = (value >> 24) - 256 if value >> 31 else value >> 24
    return prefix, (value >> 16) & 0xFF, (value >> 8) & 0xFF, value & 0xFF


def _angle(value: int, prefix: int, code: int) -> tuple[str, float]:
    if prefix not in PREFIX_RANGE:
        raise UnitError(f"0x{value:08X}: power of ten {prefix} outside "
                        f"{PREFIX_RANGE.start}..{PREFIX_RANGE.stop - 1}")
    if code not in ANGLES:
        raise UnitError(f"0x{value:08X}: unit code 0x{code:02X} is not rad (0x10), degree "
                        "(0x41) or revolution (0xB4)")
    name, rad = ANGLES[code]
    return (name if prefix == 0 else f"{10.0 ** prefix:g} {name}"), rad * 10.0 ** prefix


def position_unit(value: int) -> Unit:
    """0x60A8 as rad per step of 0x6064."""
    prefix, numerator, denominator, low = _fields(value)
    if denominator or low:
        raise UnitError(f"0x{value:08X}: a position unit has no denominator (bits 15..0 zero)")
    text, scale = _angle(value, prefix, numerator)
    return Unit(scale, text)


def velocity_unit(value: int) -> Unit:
    """0x60A9 as rad/s per step of 0x606C."""
    prefix, numerator, denominator, low = _fields(value)
    if low:
        raise UnitError(f"0x{value:08X}: bits 7..0 must be zero")
    if denominator not in TIMES:
        raise UnitError(f"0x{value:08X}: time code 0x{denominator:02X} is not second (0x03) "
                        "or minute (0x47)")
    text, scale = _angle(value, prefix, numerator)
    name, seconds = TIMES[denominator]
    return Unit(scale / seconds, f"{text}/{name}")


def encode(prefix: int, numerator: int, denominator: int = 0) -> int:
    """The UNSIGNED32 for a unit (a drive's side, and tests)."""
    return (prefix & 0xFF) << 24 | numerator << 16 | denominator << 8
