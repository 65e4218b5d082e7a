"""sarcdump's per-frame output, word for word: the text line and the --json object of a data
frame, a request, a frame without signals, and each kind of frame that is not data, in every
profile's decoder (what scripts parse; mutation testing holds these to the character)."""

from __future__ import annotations

import can
import cantools
import pytest

from sarcd.cli import dump
from sarcd.frames import cia402, odrive
from sarcd.frames.native import DEFAULT_DBC
from sarcd.inspect.decode import Decoder
from sarcd.inspect.profiles import DECODERS


def frame(arbitration_id: int, data: bytes = b"", **kw: object) -> can.Message:
    kw.setdefault("is_extended_id", False)
    return can.Message(timestamp=12.5, channel="vcan0", arbitration_id=arbitration_id,
                       data=data, **kw)


Decoders = dict[str, Decoder]


@pytest.fixture
def dec() -> Decoders:
    """Each profile's decoder, built inside the test (mutation testing swaps code after the
    import)."""
    return {kind: cls() for kind, cls in DECODERS.items()}


def test_a_data_frame_with_units_labels_floats_and_integers(dec: Decoders) -> None:
    fid, data = dec["native"].proto.encode("DriveStatus", {
        "State": 2, "FaultCode": 1, "MeasuredCurrent": 0.5, "TimeSinceCommand": 51.2,
        "Heartbeat": 3})
    d = dec["native"](frame(fid, data))
    assert d.text() == ("DriveStatus node 1: State=2 (Fault) FaultCode=1 (CommandTimeout) "
                        "MeasuredCurrent=0.5 A TimeSinceCommand=51.2 ms Heartbeat=3")
    assert d.as_json("line") == {
        "timestamp": 12.5, "channel": "vcan0", "id": 0x701, "extended": False,
        "data": data.hex().upper(), "candump": "line", "message": "DriveStatus",
        "node": 1, "signals": {
            "State": {"value": 2, "unit": "", "label": "Fault"},
            "FaultCode": {"value": 1, "unit": "", "label": "CommandTimeout"},
            "MeasuredCurrent": {"value": 0.5, "unit": "A"},
            "TimeSinceCommand": {"value": 51.2, "unit": "ms"},
            "Heartbeat": {"value": 3, "unit": ""}}}


def test_a_frame_without_signals_and_one_without_a_node(dec: Decoders) -> None:
    sync = dec["cia402"](frame(0x080))
    assert sync.text() == "SYNC" and sync.as_json("")["signals"] == {}
    nmt = dec["cia402"](frame(0x000, b"\x02\x05"))
    assert nmt.text() == "NMT: Command=2 (Stop) Node=5" and nmt.as_json("")["node"] is None


def test_a_remote_request_where_the_profile_has_them_and_where_not(dec: Decoders) -> None:
    req = dec["odrive"](frame(0x69, is_remote_frame=True, dlc=8))
    assert req.text() == "Get_Encoder_Estimates node 3: request (remote frame, dlc 8)"
    out = req.as_json("")
    assert out["request"] is True and "signals" not in out and "error" not in out
    for kind in ("native", "cia402"):
        rtr = dec[kind](frame(0x121, is_remote_frame=True, dlc=8))
        assert rtr.text() == "<remote_frame> remote request, dlc 8"
        assert {k: rtr.as_json("")[k] for k in ("message", "node", "error", "detail")} == {
            "message": None, "node": None, "error": "remote_frame",
            "detail": "remote request, dlc 8"}


@pytest.mark.parametrize("kind", sorted(DECODERS))
def test_frames_that_are_not_data_say_so(kind: str) -> None:
    dec = DECODERS[kind]()
    err = dec(frame(0, is_error_frame=True))
    assert (err.error, err.detail, err.msg.is_error_frame) == ("error_frame", "CAN error frame",
                                                               True)
    assert err.text() == "<error_frame> CAN error frame"
    ext = dec(frame(0x18FF0001, bytes(8), is_extended_id=True))
    assert ext.text() == "<unknown_id> extended ID 0x18FF0001 is not in the DBC"
    assert ext.as_json("")["extended"] is True and ext.msg.arbitration_id == 0x18FF0001


def test_a_frame_that_does_not_fit_keeps_its_name_and_node(dec: Decoders) -> None:
    short = dec["cia402"](frame(0x185, b"\x37\x12\x00"))
    assert short.text() == "TPDO1 node 5: <wrong_length> TPDO1 has 3 bytes, DBC says 6"
    assert short.as_json("")["detail"] == "TPDO1 has 3 bytes, DBC says 6"
    assert short.msg.data == bytearray(b"\x37\x12\x00")
    unknown = dec["odrive"](frame(0x7F, bytes(8)))
    assert unknown.text() == "<unknown_id> 0x7F is not in odrive-cansimple.dbc"
    assert unknown.msg is not None and unknown.msg.arbitration_id == 0x7F
    for kind in ("native", "cia402"):
        unk = dec[kind](frame(0x555, b"\x01"))
        assert unk.error == "unknown_id" and unk.msg.arbitration_id == 0x555


def test_float32_values_print_as_the_shortest_decimal(dec: Decoders) -> None:
    torque = dec["odrive"](frame(0x6E, bytes.fromhex("cdcccc3d") + bytes(4)))  # 0.1 as float32
    assert torque.text() == "Set_Input_Torque node 3: Input_Torque=0.1 Nm"
    assert torque.values["Input_Torque"] == pytest.approx(0.1, rel=1e-7)
    emcy = dec["cia402"](frame(0x85, bytes.fromhex("1023019A78563412")))
    assert emcy.text() == ("EMCY node 5: ErrorCode=8976 (ContinuousOverCurrent) "
                           "ErrorRegister=1 VendorData=78187493530")


def test_the_names_a_filter_takes_are_the_dbcs_and_sarcds_own(dec: Decoders) -> None:
    own = {"ControllerStatus", "ControllerTelemetry", "ControllerEffort"}
    for kind, dbc in (("cia402", cia402.DBC_PATH), ("odrive", odrive.DBC_PATH)):
        names = {m.name for m in cantools.database.load_file(str(dbc)).messages}
        assert set(dec[kind].messages) == names | own
    native = {m.name for m in cantools.database.load_file(str(DEFAULT_DBC)).messages}
    assert set(dec["native"].messages) == native


def test_a_dbc_the_profile_cannot_read_is_a_usage_error(capsys: pytest.CaptureFixture
                                                          ) -> None:
    rc = dump.main(["x.log", "--profile", "cia402", "--dbc", str(odrive.DBC_PATH)])
    err = capsys.readouterr().err
    assert rc == 2 and err.endswith(": Get_Encoder_Estimates.Pos_Estimate: only little-endian "
                                    "integer signals are supported\n"), err
