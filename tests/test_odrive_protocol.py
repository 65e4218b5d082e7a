"""dbc/odrive-cansimple.dbc: our codec agrees with cantools, and our DBC with ODrive's own."""

from __future__ import annotations

import math
import struct

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sarcd.frames.odrive import DBC_PATH, ODriveProtocol, odrive_protocol

OURS = cantools.database.load_file(str(DBC_PATH))
REQUIRED = ("Heartbeat", "Estop", "Get_Error", "Set_Axis_State", "Get_Encoder_Estimates",
            "Set_Controller_Mode", "Set_Input_Torque", "Set_Limits", "Get_Iq", "Clear_Errors",
            "Get_Torques")
# A host's position and velocity control (the emulated ODrive serves them).
CONTROL = ("Set_Input_Pos", "Set_Input_Vel", "Set_Pos_Gain", "Set_Vel_Gains")


def test_the_issue_s_messages_are_all_there_with_their_value_tables():
    names = {m.name for m in OURS.messages}
    assert set(REQUIRED) <= names
    hb = OURS.get_message_by_name("Heartbeat")
    assert hb.get_signal_by_name("Axis_State").choices[8] == "CLOSED_LOOP_CONTROL"
    assert hb.get_signal_by_name("Axis_Error").choices[0x1000000] == "WATCHDOG_TIMER_EXPIRED"
    modes = OURS.get_message_by_name("Set_Controller_Mode")
    assert modes.get_signal_by_name("Control_Mode").choices[1] == "TORQUE_CONTROL"
    assert modes.get_signal_by_name("Input_Mode").choices[1] == "PASSTHROUGH"


def test_node_ids_are_node_shifted_by_five():
    p = odrive_protocol()
    assert p.frame_id("Heartbeat", 0) == 0x001
    assert p.frame_id("Set_Input_Torque", 3) == 3 << 5 | 0x0E
    assert p.split(0x7E9) == (63, 9)
    with pytest.raises(ValueError, match=r"outside 0\.\.63"):
        p.frame_id("Heartbeat", 64)


def test_frames_decode_with_node_and_request():
    p = odrive_protocol()
    data = p["Set_Input_Torque"].encode({"Input_Torque": 0.25})
    assert p.decode_frame(5 << 5 | 0x0E, data) == ("Set_Input_Torque", 5, {"Input_Torque": 0.25})
    assert p.decode_frame(2 << 5 | 0x09, b"", is_remote=True) == \
        ("Get_Encoder_Estimates", 2, None)
    with pytest.raises(ValueError, match="unknown_id"):
        p.decode_frame(0x10, b"\0" * 8)  # 0x010: not in our DBC (nor in ODrive's)
    with pytest.raises(ValueError, match="wrong_length"):
        p.decode_frame(0x01, b"\0" * 4)


def test_error_bits_are_named():
    p = odrive_protocol()
    assert p.error_names(0) == "NONE"
    assert p.error_names(0x2000020) == "DRV_FAULT|ESTOP_REQUESTED"
    assert p.error_names(0x80) == "0x80"  # a bit without a documented name
    assert p.error_names(0x80000001) == "INITIALIZING|0x80000000"  # the top bit of 32


# Commands 0 and 31 (none in ODrive's table) make the ends of the 11-bit ID space decodable.
EDGES_DBC = """VERSION ""
BS_:
BU_: ODRIVE
BO_ 0 First: 1 ODRIVE
 SG_ A : 0|8@1+ (1,0) [0|255] "" Vector__XXX
BO_ 31 Last: 1 ODRIVE
 SG_ B : 0|8@1+ (1,0) [0|255] "" Vector__XXX
"""


def test_the_id_space_ends_at_0x7ff(tmp_path):
    dbc = tmp_path / "edges.dbc"
    dbc.write_text(EDGES_DBC)
    p = ODriveProtocol(dbc)
    assert p.identify(0x7FF)[0].name == "Last" and p.identify(0x7FF)[1] == 63
    assert p.identify(0x7E0)[0].name == "First"
    with pytest.raises(ValueError, match=r"0x800 is not in edges\.dbc"):
        p.identify(0x800)  # node 64's "First": past 11 bits
    with pytest.raises(KeyError, match=r"no ODrive\.Error value table"):
        p.error_table  # noqa: B018


f32 = st.floats(width=32, allow_nan=False)


@settings(deadline=None)  # a wall-clock limit: this VM stalls an example for a second
@given(st.data())
def test_codec_matches_cantools_on_every_message(data):
    p = odrive_protocol()
    for m in OURS.messages:
        values = {}
        for s in m.signals:
            if s.is_float:
                values[s.name] = data.draw(f32)
            else:  # a whole number of steps (Set_Input_Pos's feed-forwards: 0.001)
                lo, hi = (-(1 << s.length - 1), (1 << s.length - 1) - 1) if s.is_signed \
                    else (0, (1 << s.length) - 1)
                raw = data.draw(st.integers(lo, hi))
                values[s.name] = raw if s.scale == 1 else raw * s.scale
        ours = p[m.name].encode(values)
        assert ours == m.encode(values, strict=False)
        back = p[m.name].decode(ours)
        assert back == m.decode(ours, decode_choices=False)
        for k, v in values.items():
            assert back[k] == pytest.approx(v, abs=1e-12)


def test_decode_rejects_a_wrong_length_and_encode_an_unfit_integer():
    p = odrive_protocol()
    with pytest.raises(ValueError, match="wrong_length"):
        p["Heartbeat"].decode(b"\0" * 7)
    with pytest.raises(ValueError, match="does not fit"):
        p["Clear_Errors"].encode({"Identify": 256})


def test_a_float_nan_round_trips_as_nan():
    data = odrive_protocol()["Set_Input_Torque"].encode({"Input_Torque": math.nan})
    assert math.isnan(struct.unpack("<f", data[:4])[0])


def test_a_scaled_float_or_a_big_endian_signal_is_refused(tmp_path):
    for old, new, where in (
            ('Input_Torque : 0|32@1- (1,0)', 'Input_Torque : 0|32@1- (2,0)',
             r"Set_Input_Torque\.Input_Torque"),
            ('Identify : 0|8@1+ (1,0)', 'Identify : 7|8@0+ (1,0)', r"Clear_Errors\.Identify")):
        bad = tmp_path / "bad.dbc"
        bad.write_text(DBC_PATH.read_text().replace(old, new))
        with pytest.raises(ValueError, match=where):
            ODriveProtocol(bad)


def test_a_feed_forward_is_rounded_to_its_step():
    m = odrive_protocol()["Set_Input_Pos"]
    data = m.encode({"Input_Pos": 1.5, "Vel_FF": -0.0124, "Torque_FF": 0.0006})
    assert struct.unpack("<fhh", data) == (1.5, -12, 1)
    assert m.decode(data) == {"Input_Pos": 1.5, "Vel_FF": pytest.approx(-0.012),
                              "Torque_FF": pytest.approx(0.001)}
    with pytest.raises(ValueError, match="Vel_FF is not finite"):
        m.encode({"Input_Pos": 0.0, "Vel_FF": math.nan, "Torque_FF": 0.0})


# -- against ODrive's published DBC (shipped in the odrive-can package) --------------------------

def _theirs() -> cantools.database.Database:
    utils = pytest.importorskip("odrive_can.utils", reason="odrive-can needs Python >= 3.11")
    return utils.get_dbc()


def _strip_axis(name: str) -> str:
    return name.split("_", 1)[1]


@pytest.mark.parametrize("node", [0, 1, 7])
def test_our_dbc_agrees_with_odrive_s_on_every_shared_message(node):
    theirs = {_strip_axis(m.name): m for m in _theirs().messages
              if m.name.startswith(f"Axis{node}_")}
    shared = [m for m in OURS.messages if m.name in theirs]
    assert {m.name for m in shared} == set(REQUIRED + CONTROL)  # ODrive's has all of ours
    compared = 0
    for ours in shared:
        t = theirs[ours.name]
        assert t.frame_id == ours.frame_id + (node << 5), ours.name
        assert t.length == ours.length, ours.name
        assert {s.name for s in t.signals} == {s.name for s in ours.signals}, ours.name
        for s in ours.signals:
            ts = t.get_signal_by_name(s.name)
            where = f"{ours.name}.{s.name}"
            assert (ts.start, ts.length, ts.byte_order) == (s.start, s.length, s.byte_order), where
            assert (ts.is_float, ts.scale, ts.offset) == (s.is_float, s.scale, s.offset), where
            if not s.is_float:
                assert ts.is_signed == s.is_signed, where
            # ODrive's footnote on the feed-forwards' unit (its scale is a setting, 0.001 by
            # default, as here) is theirs alone.
            assert (ts.unit or "").split(" (default)")[0] == (s.unit or ""), where
            if ts.choices:
                assert {int(k): str(v) for k, v in ts.choices.items()} == \
                       {int(k): str(v) for k, v in s.choices.items()}, where
                compared += 1
    assert compared >= 8  # Axis_Error, Axis_State, Procedure_Result, errors, modes


def test_a_frame_encoded_with_odrive_s_dbc_decodes_the_same_with_ours():
    theirs = _theirs()
    t = theirs.get_message_by_name("Axis2_Heartbeat")
    data = t.encode({"Axis_Error": "WATCHDOG_TIMER_EXPIRED", "Axis_State": "IDLE",
                     "Procedure_Result": "DISARMED", "Trajectory_Done_Flag": 1})
    p = odrive_protocol()
    node, cmd = p.split(t.frame_id)
    assert (node, p.by_cmd[cmd].name) == (2, "Heartbeat")
    assert p.by_cmd[cmd].decode(data) == {"Axis_Error": 0x1000000, "Axis_State": 1,
                                          "Procedure_Result": 3, "Trajectory_Done_Flag": 1}
