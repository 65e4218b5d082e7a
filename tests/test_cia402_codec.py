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


def _record_od() -> canopen.objectdictionary.ObjectDictionary:
    """An object dictionary with a record whose sub-entries are mappable: the EDS has none, and
    a mapping names a record's entry by its subindex."""
    od = canopen.objectdictionary
    out = od.ObjectDictionary()
    record = od.ODRecord("Pair", 0x2000)
    for sub, name, kind in ((1, "A", od.INTEGER16), (2, "B", od.UNSIGNED32),
                            (3, "C", od.UNSIGNED32)):
        var = od.ODVariable(name, 0x2000, sub)
        var.data_type, var.access_type, var.pdo_mappable = kind, "rw", True
        record.add_member(var)
    out.add_object(record)
    return out


def test_a_record_entry_is_mapped_by_its_subindex() -> None:
    od = _record_od()
    entries = entries_from_od(od, (0x20000110, 0x20000220), receive=True)
    assert [(e.index, e.subindex, e.bits, e.signed) for e in entries] == [
        (0x2000, 1, 16, True), (0x2000, 2, 32, False)]
    codec = PdoCodec(entries)
    assert codec.keys == ((0x2000, 1), (0x2000, 2)) and codec.size == 6
    assert codec.decode(codec.encode([-2, 0xDEADBEEF])) == (-2, 0xDEADBEEF)
    assert codec.encode([-2, 1]) == b"\xfe\xff\x01\x00\x00\x00"


def test_a_mapping_of_exactly_64_bits_fits_and_one_more_does_not() -> None:
    od = _record_od()
    full = entries_from_od(od, (0x20000220, 0x20000320), receive=False)
    assert sum(e.bits for e in full) == 64
    with pytest.raises(MappingError) as err:
        entries_from_od(od, (0x20000220, 0x20000320, 0x20000110), receive=False)
    assert (err.value.abort, str(err.value)) == (0x06040042, "mapping exceeds 64 bits")


@pytest.mark.parametrize(("words", "text"), [
    ((0x20000410,), "0x2000:04 does not exist"),
    ((0x21000010,), "0x2100:00 does not exist"),
    ((0x20000120,), "0x2000:01 (32 bits) cannot be mapped"),
])
def test_the_refusals_name_the_entry(words, text) -> None:
    with pytest.raises(MappingError) as err:
        entries_from_od(_record_od(), words, receive=True)
    assert str(err.value) == text
