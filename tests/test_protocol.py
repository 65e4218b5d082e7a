"""The DBC codec: identical to cantools, range-checked, node ids in the frame IDs."""

from __future__ import annotations

import random
import subprocess
import sys

import pytest

from sarcd.frames.native import DEFAULT_DBC, FrameError, Protocol

P = Protocol()
NAMES = ("Sync", "CurrentCommand", "DriveFeedback", "DriveStatus", "ControllerStatus")


def random_values(codec, rng: random.Random) -> dict[str, float]:
    out = {}
    for s in codec.signals:
        lo = s.minimum if s.minimum is not None else s.raw_min * s.scale + s.offset
        hi = s.maximum if s.maximum is not None else s.raw_max * s.scale + s.offset
        raw = rng.randint(round((lo - s.offset) / s.scale), round((hi - s.offset) / s.scale))
        out[s.name] = raw * s.scale + s.offset
    return out


def test_dbc_has_the_named_messages_within_classic_can() -> None:
    assert set(NAMES) <= set(P.messages)
    for m in P.db.messages:
        assert m.length <= 8 and not m.is_extended_frame
        # The DBC shows node 1; the one Sync per cycle is for every node (node field 0).
        assert m.frame_id & 0xF == (0 if m.name == "Sync" else 1)


@pytest.mark.parametrize("name", NAMES)
def test_fast_codec_identical_to_cantools(name: str) -> None:
    rng = random.Random(name)
    msg = P.db.get_message_by_name(name)
    codec = P[name]
    for _ in range(500):
        values = random_values(codec, rng)
        ours = codec.encode(values)
        assert ours == msg.encode(values, scaling=True, strict=True)
        theirs = msg.decode(ours, decode_choices=False)
        mine = codec.decode(ours)
        assert mine.keys() == theirs.keys()
        for k in mine:
            assert mine[k] == pytest.approx(theirs[k], abs=1e-12), k


def test_round_trip_values() -> None:
    fid, data = P.encode("CurrentCommand", {"Current": -12.345, "Counter": 200, "Enable": 1})
    assert fid == 0x111 and len(data) == 4
    name, node, v = P.decode(fid, data)
    assert (name, node, v["Counter"], v["Enable"]) == ("CurrentCommand", 1, 200, 1)
    assert v["Current"] == pytest.approx(-12.345, abs=0.0011)  # half a 2 mA step


def test_node_id_moves_ids() -> None:
    p3 = Protocol(node_id=3)
    assert p3.ids["DriveFeedback"] == 0x123 and p3.ids["DriveStatus"] == 0x703
    name, node, _ = P.decode(0x123, p3.encode("DriveFeedback", {
        "Position": 5, "Velocity": 0.5, "Counter": 1, "Enabled": 1, "Fault": 0,
        "EncoderError": 0})[1])
    assert (name, node) == ("DriveFeedback", 3)
    with pytest.raises(ValueError):
        Protocol(node_id=16)


def test_bad_frames_are_classified() -> None:
    with pytest.raises(FrameError) as e:
        P.decode(0x555, b"\x00")
    assert e.value.kind == "unknown_id"
    with pytest.raises(FrameError) as e:
        P.decode(0x121, b"\x00" * 7)
    assert e.value.kind == "wrong_length"
    with pytest.raises(FrameError) as e:
        P.decode(0x701, bytes([3, 0, 0, 0, 0, 0, 0, 0]))  # State 3 is not in 0..2
    assert e.value.kind == "out_of_range"


def test_encode_rejects_nan_and_out_of_range() -> None:
    for bad in (float("nan"), float("inf"), 70.0):
        with pytest.raises(FrameError):
            P.encode("CurrentCommand", {"Current": bad, "Counter": 0, "Enable": 1})


def test_cantools_dump_is_readable() -> None:
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(DEFAULT_DBC)],
                         capture_output=True, text=True, check=True).stdout
    for name in NAMES:
        assert f"Name:           {name}" in out


def test_canmatrix_loads_the_dbc() -> None:
    canmatrix = pytest.importorskip("canmatrix.formats")
    dbs = canmatrix.loadp_flat(str(DEFAULT_DBC))
    assert {f.name for f in dbs.frames} >= set(NAMES)


@pytest.mark.parametrize(("message", "signal", "enum"), [
    ("ControllerStatus", "State", "ControllerState"), ("ControllerStatus", "FaultCode",
                                                       "ControllerFault"),
    ("DriveStatus", "State", "DriveState"), ("DriveStatus", "FaultCode", "DriveFault")])
def test_state_and_fault_enums_are_the_dbc_value_tables(message: str, signal: str,
                                                        enum: str) -> None:
    from sarcd.frames import states

    sig = P[message].by_name[signal]
    # The DBC's "None" is the enum's NoFault (None is Python's).
    assert {m.value: m.name for m in getattr(states, enum)} == \
        {k: "NoFault" if v == "None" else v for k, v in sig.choices.items()}
    # The signal's range is the table's: telemetry clips to it, so a code past it would go out
    # as another code.
    assert (sig.minimum, sig.maximum) == (0, max(getattr(states, enum)))
