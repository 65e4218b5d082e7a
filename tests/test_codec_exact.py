"""sarcd.frames.codec on its own: any DBC layout it accepts (offsets, integer scales, signed
and unsigned, float32) encodes and decodes as cantools does, and every refusal has its counter
kind and its words. The shipped DBCs have no offset and no integer scale above 1, so their own
tests (test_protocol.py, test_odrive_protocol.py) cannot tell those terms' signs apart.

The protocols are built inside each test, not at import: a layout worked out at collection
would hide a change to the code that works it out (mutmut's mutants are switched on per test).
"""

from __future__ import annotations

import math
import random
import re

import cantools
import pytest

from sarcd.frames.codec import FrameError, MessageLayout, read_dbc
from sarcd.frames.native import DEFAULT_DBC, Protocol
from sarcd.frames.odrive import DBC_PATH, ODriveProtocol
from tests.test_protocol import random_values

DBC = """\
VERSION ""

NS_ :

BS_:

BU_: A

BO_ 256 Mixed: 8 A
 SG_ Temp : 0|8@1- (0.5,-40) [-100|20] "degC" A
 SG_ Gear : 8|4@1+ (2,1) [1|31] "" A
 SG_ Mode : 12|4@1+ (1,0) [0|9] "" A
 SG_ Level : 16|16@1+ (0.01,5) [5|600] "V" A
 SG_ Tilt : 32|32@1- (1,-3) [-1000000|1000000] "" A

BO_ 257 Float: 6 A
 SG_ X : 0|32@1- (1,0) [0|0] "" A
 SG_ Y : 32|16@1- (1,0) [-32768|32767] "" A

BO_ 258 Open: 2 A
 SG_ Free : 0|16@1- (1,0) [0|0] "" A

VAL_ 256 Mode 0 "Idle" 1 "Run" ;
SIG_VALTYPE_ 257 X : 1;
"""
ZERO = {"Temp": 0.0, "Gear": 1, "Mode": 0, "Level": 5.0, "Tilt": 0}


@pytest.fixture
def dbc(tmp_path):
    path = tmp_path / "mixed.dbc"
    path.write_text(DBC)
    db, messages = read_dbc(path, lambda s: True, "anything")
    return db, {m.name: sigs for m, sigs in messages}


def layout(dbc, name: str, checked: bool) -> MessageLayout:
    db, sigs = dbc
    return MessageLayout(name, db.get_message_by_name(name).length, sigs[name], checked)


def refusal(call, *args) -> tuple[str, str]:
    with pytest.raises(FrameError) as e:
        call(*args)
    return e.value.kind, str(e.value)


def test_the_signal_codecs_carry_what_cantools_read(dbc) -> None:
    db, sigs = dbc
    for name, codecs in sigs.items():
        for ours, theirs in zip(codecs, db.get_message_by_name(name).signals, strict=True):
            assert (ours.name, ours.start, ours.length, ours.signed, ours.is_float,
                    ours.scale, ours.offset, ours.minimum, ours.maximum) == (
                theirs.name, theirs.start, theirs.length, theirs.is_signed, theirs.is_float,
                theirs.scale, theirs.offset, theirs.minimum, theirs.maximum)
    by = {s.name: s for codecs in sigs.values() for s in codecs}
    assert (by["Temp"].unit, by["Level"].unit, by["Gear"].unit) == ("degC", "V", "")
    assert by["Mode"].choices == {0: "Idle", 1: "Run"} and by["Gear"].choices == {}
    # Whole scale and whole offset, both: only then is a decoded value an int.
    assert {n: s.integer for n, s in by.items()} == {
        "Temp": False, "Gear": True, "Mode": True, "Level": False, "Tilt": True, "X": True,
        "Y": True, "Free": True}


@pytest.mark.parametrize("checked", [True, False])
def test_offsets_and_integer_scales_match_cantools(dbc, checked: bool) -> None:
    db, sigs = dbc
    msg, lay = db.get_message_by_name("Mixed"), layout(dbc, "Mixed", checked)
    rng = random.Random(7)
    edges = [{s.name: (s.minimum if k == 0 else s.maximum) for s in sigs["Mixed"]}
             for k in (0, 1)]
    for values in edges + [random_values(lay, rng) for _ in range(300)]:
        data = lay.encode(values)
        assert data == msg.encode(values, strict=True)
        ours, theirs = lay.decode(data), msg.decode(data, decode_choices=False)
        assert ours == pytest.approx(theirs, rel=0, abs=1e-12)
        assert {k: type(v) for k, v in ours.items()} == {k: type(v) for k, v in theirs.items()}
        assert ours == pytest.approx(values, rel=0, abs=1e-9)


def test_the_raw_extremes_of_each_width_and_sign(dbc) -> None:
    db, _ = dbc
    msg, lay = db.get_message_by_name("Float"), layout(dbc, "Float", checked=False)
    for x, y in ((-1.5, -32768), (2.0 ** 127, 32767), (0.0, -1), (-0.0, 0)):
        data = lay.encode({"X": x, "Y": y})
        assert data == msg.encode({"X": x, "Y": y}, strict=False)
        assert lay.decode(data) == {"X": x, "Y": y}
    mixed = layout(dbc, "Mixed", checked=False)
    # Every unsigned bit set (Gear and Mode: 15, Level: 65535); the signed ones at -1.
    data = bytes([0xFF] * 8)
    theirs = db.get_message_by_name("Mixed").decode(data, decode_choices=False)
    assert mixed.decode(data) == theirs == {
        "Temp": -40.5, "Gear": 31, "Mode": 15, "Level": pytest.approx(660.35), "Tilt": -4}


def test_checked_refuses_outside_the_dbc_range_even_where_the_bits_would_fit(dbc) -> None:
    checked, free = layout(dbc, "Mixed", True), layout(dbc, "Mixed", False)
    assert refusal(checked.encode, {**ZERO, "Mode": 12}) == (
        "encode", "encode: Mixed.Mode=12 outside [0, 9]")
    assert refusal(checked.encode, {**ZERO, "Temp": 20.5}) == (
        "encode", "encode: Mixed.Temp=20.5 outside [-100, 20]")
    assert refusal(checked.encode, {**ZERO, "Temp": -100.5}) == (
        "encode", "encode: Mixed.Temp=-100.5 outside [-100, 20]")
    data = free.encode({**ZERO, "Mode": 12})
    assert free.decode(data)["Mode"] == 12
    assert refusal(checked.decode, data) == (
        "out_of_range", "out_of_range: Mixed.Mode=12 outside [0, 9]")


def test_checked_a_signal_with_no_dbc_range_takes_its_whole_width(dbc) -> None:
    open_ = layout(dbc, "Open", checked=True)
    for v in (-32768, -1, 0, 32767):
        assert open_.decode(open_.encode({"Free": v})) == {"Free": v}
    assert refusal(open_.encode, {"Free": 32768}) == (
        "encode", "encode: Open.Free=32768 does not fit 16 signed bits")


def test_checked_decode_refuses_one_step_past_either_end(dbc) -> None:
    free, checked = layout(dbc, "Mixed", False), layout(dbc, "Mixed", True)
    for name, value in (("Tilt", -1_000_001), ("Tilt", 1_000_001), ("Mode", 10)):
        data = free.encode({**ZERO, name: value})
        kind, text = refusal(checked.decode, data)
        assert (kind, text.split(" outside ")[0]) == (
            "out_of_range", f"out_of_range: Mixed.{name}={value}")
    for value in (-1_000_000, 1_000_000):
        assert checked.decode(free.encode({**ZERO, "Tilt": value}))["Tilt"] == value


def test_unchecked_an_unscaled_integer_must_be_exact_and_a_scaled_one_is_rounded(dbc) -> None:
    free, checked = layout(dbc, "Mixed", False), layout(dbc, "Mixed", True)
    assert refusal(free.encode, {**ZERO, "Mode": 2.5}) == (
        "encode", "encode: Mixed.Mode=2.5 is not an integer")
    # Checked, a value between steps is the nearest step (as cantools encodes it).
    assert checked.decode(checked.encode({**ZERO, "Mode": 2.4}))["Mode"] == 2
    # An offset or a scale is a step: (2.4 + 3) / 1 -> 5 -> 2; (4.2 - 1) / 2 -> 1.6 -> 2 -> 5.
    back = free.decode(free.encode({**ZERO, "Tilt": 2.4, "Gear": 4.2}))
    assert (back["Tilt"], back["Gear"]) == (2, 5)
    assert refusal(free.encode, {**ZERO, "Level": math.inf}) == (
        "encode", "encode: Mixed.Level is not finite: inf")
    assert refusal(checked.encode, {**ZERO, "Temp": math.nan}) == (
        "encode", "encode: Mixed.Temp is not finite: nan")


def test_what_does_not_fit_its_bits_or_is_missing_is_named(dbc) -> None:
    free, flt = layout(dbc, "Mixed", False), layout(dbc, "Float", False)
    assert refusal(free.encode, {**ZERO, "Mode": 16}) == (
        "encode", "encode: Mixed.Mode=16 does not fit 4 unsigned bits")
    assert refusal(free.encode, {**ZERO, "Mode": -1}) == (
        "encode", "encode: Mixed.Mode=-1 does not fit 4 unsigned bits")
    assert refusal(flt.encode, {"X": 0.0, "Y": 32768}) == (
        "encode", "encode: Float.Y=32768 does not fit 16 signed bits")
    assert refusal(flt.encode, {"X": 0.0, "Y": -32769}) == (
        "encode", "encode: Float.Y=-32769 does not fit 16 signed bits")
    assert refusal(free.encode, {k: v for k, v in ZERO.items() if k != "Level"}) == (
        "encode", "encode: Mixed.Level missing")
    assert refusal(free.decode, bytes(7)) == (
        "wrong_length", "wrong_length: Mixed has 7 bytes, DBC says 8")
    assert refusal(flt.decode, bytes(8)) == (
        "wrong_length", "wrong_length: Float has 8 bytes, DBC says 6")


def test_a_fresh_native_protocol_is_cantools_on_every_message_and_node() -> None:
    db = cantools.database.load_file(str(DEFAULT_DBC))
    rng = random.Random(3)
    for node in (0, 1, 7, 15):
        p = Protocol(node_id=node)
        assert p.node_id == node and p.dbc_path == DEFAULT_DBC
        for m in db.messages:
            codec = p[m.name]
            assert (codec.name, codec.length, codec.checked, codec.base_id, codec.comment) == (
                m.name, m.length, True, m.frame_id, m.comment or "")
            want_id = m.frame_id if m.name == "Sync" else m.frame_id & ~0xF | node
            assert p.ids[m.name] == codec.frame_id(node) == want_id
            values = random_values(codec, rng)
            fid, data = p.encode(m.name, values)
            assert (fid, data) == (want_id, m.encode(values, strict=True))
            name, from_node, back = p.decode(fid, data)
            want_node = 0 if m.name == "Sync" else node
            assert (name, from_node) == (m.name, want_node)
            assert back == pytest.approx(m.decode(data, decode_choices=False), rel=0,
                                         abs=1e-12)
        # Checked: a native value outside its DBC range is refused, not sent.
        with pytest.raises(FrameError, match=r"CurrentCommand\.Enable=2 outside \[0, 1\]"):
            p.encode("CurrentCommand", {"Current": 0.0, "Counter": 0, "Enable": 2})


def test_the_native_node_range_and_unknown_ids() -> None:
    assert Protocol(node_id=0).ids["DriveFeedback"] == 0x120
    assert Protocol(node_id=15).ids["DriveFeedback"] == 0x12F
    for bad in (-1, 16):
        with pytest.raises(ValueError) as e:
            Protocol(node_id=bad)
        assert str(e.value) == f"node id {bad} outside 0..15"
    p = Protocol()
    assert p.node_id == 1 and p.ids["CurrentCommand"] == 0x111
    # The daemon's current limit is read from the DBC through this.
    current = cantools.database.load_file(str(DEFAULT_DBC)).get_message_by_name(
        "CurrentCommand").get_signal_by_name("Current")
    assert p["CurrentCommand"].by_name["Current"].maximum == current.maximum
    assert refusal(p.decode, 0x555, b"") == ("unknown_id", "unknown_id: 0x555 is not in sarcd.dbc")
    # An extended ID whose low 11 bits are ours is not ours.
    assert refusal(p.decode, 0x800 | 0x121, bytes(8))[0] == "unknown_id"
    with pytest.raises(ValueError) as e:
        Protocol(DBC_PATH)
    assert "only little-endian integer signals are supported" in str(e.value)


def test_a_fresh_odrive_protocol_is_cantools_on_every_message() -> None:
    db = cantools.database.load_file(str(DBC_PATH))
    p = ODriveProtocol()
    assert p.dbc_path == DBC_PATH and set(p.messages) == {m.name for m in db.messages}
    rng = random.Random(5)
    for m in db.messages:
        ours = p[m.name]
        assert (ours.name, ours.cmd, ours.length, ours.checked) == (
            m.name, m.frame_id, m.length, False)
        assert p.by_cmd[m.frame_id] is ours and p.cmd[m.name] == m.frame_id
        values = {}
        for s in m.signals:
            if s.is_float:
                values[s.name] = rng.uniform(-1e3, 1e3)
            else:
                lo, hi = (-(1 << s.length - 1), (1 << s.length - 1) - 1) if s.is_signed \
                    else (0, (1 << s.length) - 1)
                values[s.name] = rng.randint(lo, hi) * s.scale
        data = ours.encode(values)
        assert data == m.encode(values, strict=False)
        assert ours.decode(data) == m.decode(data, decode_choices=False)
        name, node, back = p.decode_frame(p.frame_id(m.name, 9), data)
        assert (name, node, back) == (m.name, 9, ours.decode(data))


def test_odrive_node_range_and_unknown_commands() -> None:
    p = ODriveProtocol()
    assert p.frame_id("Heartbeat", 63) == 63 << 5 | 0x01
    for bad in (-1, 64):
        with pytest.raises(ValueError) as e:
            p.frame_id("Heartbeat", bad)
        assert str(e.value) == f"ODrive node id {bad} outside 0..63"
    assert refusal(p.decode_frame, 0x020, b"") == (
        "unknown_id", "unknown_id: 0x20 is not in odrive-cansimple.dbc")
    assert refusal(p.decode_frame, 0x800 | 0x021, bytes(8))[0] == "unknown_id"
    assert p.decode_frame(0x021, b"", is_remote=True) == ("Heartbeat", 1, None)


def test_odrive_choice_names_a_value_or_gives_its_number() -> None:
    p = ODriveProtocol()
    assert p.choice("Heartbeat", "Axis_State", 8) == "CLOSED_LOOP_CONTROL"
    assert p.choice("Heartbeat", "Axis_State", 99) == "99"
    with pytest.raises(KeyError) as e:
        p.choice("Heartbeat", "No_Such_Signal", 0)
    assert e.value.args == ("Heartbeat.No_Such_Signal",)


def test_odrive_takes_node_0_ids_up_to_0x1f_and_refuses_the_next(tmp_path) -> None:
    text = DBC_PATH.read_text()
    heartbeat = cantools.database.load_file(str(DBC_PATH)).get_message_by_name("Heartbeat")
    for frame_id, ok in ((0x1F, True), (0x20, False)):
        path = tmp_path / f"heartbeat-{frame_id}.dbc"
        # The message and every line that names it by its ID (comments, value tables).
        path.write_text(re.sub(rf"^(BO_|CM_ SG_|VAL_) {heartbeat.frame_id} ",
                               rf"\g<1> {frame_id} ", text, flags=re.M))
        if ok:
            assert ODriveProtocol(path).cmd["Heartbeat"] == 0x1F
            continue
        with pytest.raises(ValueError) as e:
            ODriveProtocol(path)
        assert str(e.value) == f"{path}: Heartbeat is not a node-0 ID (0x20)"
    big_endian = tmp_path / "big-endian.dbc"
    big_endian.write_text(text.replace("Identify : 0|8@1+ (1,0)", "Identify : 7|8@0+ (1,0)"))
    with pytest.raises(ValueError) as e:
        ODriveProtocol(big_endian)
    assert str(e.value) == (f"{big_endian}: Clear_Errors.Identify: only little-endian "
                            "unscaled float32 and integer signals are supported")
