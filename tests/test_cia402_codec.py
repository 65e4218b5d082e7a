"""The fast PDO codec is byte-identical to python-canopen's PdoMap encode and decode, for the
mappings the link writes (the EDS defaults) and for any value of their types."""

from __future__ import annotations

import canopen
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sarcd.link.cia402 import DEFAULT_EDS, RPDO1, TPDO1, TPDO2
from sarcd.link.pdo_codec import MappingError, PdoCodec, entries_from_od

NET = canopen.Network()  # no bus: only the PdoMap objects are used
NODE = canopen.RemoteNode(1, str(DEFAULT_EDS))
NET.add_node(NODE)
NODE.tpdo.read(from_od=True)
NODE.rpdo.read(from_od=True)
OD = NODE.object_dictionary

CASES = [(NODE.rpdo[1], RPDO1, True), (NODE.tpdo[1], TPDO1, False),
         (NODE.tpdo[2], TPDO2, False)]


def test_the_link_mappings_are_the_eds_defaults() -> None:
    for pdo, words, _ in CASES:
        assert [(v.index << 16 | v.subindex << 8 | v.length) for v in pdo] == list(words)
        assert pdo.trans_type == 1 and pdo.enabled


def value_of(entry) -> st.SearchStrategy[int]:
    lo = -(1 << (entry.bits - 1)) if entry.signed else 0
    hi = (1 << (entry.bits - 1)) - 1 if entry.signed else (1 << entry.bits) - 1
    return st.integers(lo, hi)


@pytest.mark.parametrize(("pdo", "words", "receive"), CASES)
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_encode_and_decode_match_python_canopen(pdo, words, receive, data) -> None:
    codec = PdoCodec(entries_from_od(OD, words, receive))
    values = [data.draw(value_of(e)) for e in codec.entries]
    for var, v in zip(pdo, values, strict=True):
        var.raw = v
    assert codec.encode(values) == bytes(pdo.data)
    frame = data.draw(st.binary(min_size=codec.size, max_size=codec.size))
    pdo.data = bytearray(frame)
    assert codec.decode(frame) == tuple(var.raw for var in pdo)


def test_a_frame_of_the_wrong_length_is_refused() -> None:
    codec = PdoCodec(entries_from_od(OD, TPDO1, receive=False))
    with pytest.raises(ValueError, match="5 bytes, mapping has 6"):
        codec.decode(b"\0" * 5)


@pytest.mark.parametrize(("words", "receive", "abort"), [
    ((0x60410010,), True, 0x06040041),  # the read-only statusword cannot be received
    ((0x60600010,), False, 0x06040041),  # 16 bits of an INTEGER8
    ((0x50000010,), False, 0x06020000),  # no such object
    ((0x60640020, 0x60640020, 0x60640020), False, 0x06040042),  # 96 bits
])
def test_mappings_cia301_refuses(words, receive, abort) -> None:
    with pytest.raises(MappingError) as err:
        entries_from_od(OD, words, receive)
    assert err.value.abort == abort


def test_a_read_write_object_maps_both_ways() -> None:
    for receive in (True, False):
        [entry] = entries_from_od(OD, (0x60710010,), receive)
        assert (entry.index, entry.bits, entry.signed) == (0x6071, 16, True)
