"""sarcdump --stats counts stuff bits over the frame with its real CRC-15 (ISO 11898-1)."""

from __future__ import annotations

from sarcd.inspect.busstats import _bits, _crc15


def test_crc15_is_the_can_polynomial() -> None:
    # The catalogued check value of CRC-15/CAN (poly 0x4599, init 0, no reflection, no xor
    # out) over the ASCII string "123456789".
    bits = [b for byte in b"123456789" for b in _bits(byte, 8)]
    assert _crc15(bits) == 0x059E
    # A stream followed by its own CRC leaves a zero remainder.
    assert _crc15(bits + _bits(0x059E, 15)) == 0
