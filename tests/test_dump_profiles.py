"""sarcdump in the drive profiles' own ID schemes (--profile cia402, odrive): frames made by
peers that are not ours (python-canopen's master and slave; a session of the real daemon with
the emulated drive) decoded as cantools decodes them with the profile's DBC, sarcd's own
telemetry among them, and the options that read native frames only refused."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import can
import canopen
import cantools
import pytest

from sarcd.cli import dump
from sarcd.frames import cia402, odrive
from sarcd.inspect.candump import format_line
from sarcd.inspect.profiles import DECODERS, Cia402Decoder, ODriveDecoder
from sarcd.link.profiles import KINDS
from tests.harness import new_channel
from tests.test_link_daemon import NODE, drive_side, run_daemon

EDS = str(cia402.DBC_PATH.with_suffix(".eds"))
OWN = {"ControllerStatus", "ControllerTelemetry", "ControllerEffort"}
OUR_ODRIVE_DBC = cantools.database.load_file(str(odrive.DBC_PATH))  # node 0's IDs
try:  # ODrive's own published DBC, as the odrive-can client ships it (Python >= 3.11)
    from odrive_can.utils import get_dbc
    THEIR_ODRIVE_DBC = get_dbc()  # Axis0_..Axis7_ messages, each at its axis's own ID
except ImportError:
    THEIR_ODRIVE_DBC = None


def frame(arbitration_id: int, data: bytes = b"", **kw: object) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, **kw)


def cia402_template(arbitration_id: int) -> int:
    """The ID cia402.dbc holds the frame's message under: node 1's, or the exact ID of the
    frames no node sends (NMT, SYNC) and of the master's heartbeat."""
    if arbitration_id in (0x000, 0x080, 0x77F):
        return arbitration_id
    return (arbitration_id & ~cia402.NODE_MASK) | cia402.TEMPLATE_NODE


def odrive_references(m: can.Message) -> list[tuple[str, dict]]:
    """(message, values) of an ODrive frame as cantools reads it with our DBC and, where
    installed, with ODrive's published DBC, which names the axis too (axes 0..7)."""
    data = bytes(m.data)
    ref = OUR_ODRIVE_DBC.get_message_by_frame_id(m.arbitration_id & odrive.CMD_MASK)
    out = [(ref.name, ref.decode(data, decode_choices=False))]
    if THEIR_ODRIVE_DBC is not None and m.arbitration_id >> odrive.CMD_BITS < 8:
        ref = THEIR_ODRIVE_DBC.get_message_by_frame_id(m.arbitration_id)
        axis, name = ref.name.split("_", 1)
        assert axis == f"Axis{m.arbitration_id >> odrive.CMD_BITS}"
        out.append((name, ref.decode(data, decode_choices=False)))
    return out


def test_every_link_profile_has_a_decoder() -> None:
    assert set(DECODERS) == set(KINDS)


def test_python_canopen_frames_decode_as_cantools_reads_them() -> None:
    """A python-canopen master (NMT, SYNC, SDO, RPDO) and a python-canopen slave built from
    our EDS (SDO responses, TPDO, EMCY, heartbeats), node 5, tapped off one bus."""
    logging.getLogger("canopen").setLevel(logging.CRITICAL)
    ch = new_channel()
    tap = can.Bus(interface="virtual", channel=ch)
    master, slave = canopen.Network(), canopen.Network()
    master.connect(interface="virtual", channel=ch)
    slave.connect(interface="virtual", channel=ch)
    try:
        local = slave.create_node(5, EDS)
        remote = master.add_node(5, EDS)
        remote.sdo.RESPONSE_TIMEOUT = 5.0  # the slave is a thread of this loaded process
        master.nmt.send_command(0x01)
        remote.nmt.state = "OPERATIONAL"
        master.sync.transmit()
        remote.sdo.upload(0x6041, 0)
        remote.sdo.download(0x6071, 0, (-120).to_bytes(2, "little", signed=True))
        remote.rpdo.read(from_od=True)
        remote.rpdo[1]["Controlword"].raw = 0x0F
        remote.rpdo[1]["Target torque"].raw = -120
        remote.rpdo[1].transmit()
        local.tpdo.read(from_od=True)
        local.tpdo[1]["Statusword"].raw = 0x1237
        local.tpdo[1]["Position actual value"].raw = -5000
        local.tpdo[1].transmit()
        local.emcy.send(0x2310, 1)
        local.nmt.state = "OPERATIONAL"
        local.nmt.send_command(0x05)  # one heartbeat-sized NMT state frame
    finally:
        master.disconnect()
        slave.disconnect()
    frames = []
    while (m := tap.recv(timeout=0.2)) is not None:
        frames.append(m)
    tap.shutdown()
    db = cantools.database.load_file(str(cia402.DBC_PATH))
    dec = Cia402Decoder()
    seen = {}
    for m in frames:
        d = dec(m)
        assert d.error is None, (hex(m.arbitration_id), d.text())
        ref = db.get_message_by_frame_id(cia402_template(m.arbitration_id))
        assert d.name == ref.name
        assert d.values == pytest.approx(ref.decode(bytes(m.data), decode_choices=False))
        assert d.node == (None if m.arbitration_id in (0x000, 0x080) else 5)
        seen.setdefault(d.name, d)
    assert {"NMT", "SYNC", "SDO_Request", "SDO_Response", "RPDO1", "TPDO1", "EMCY"} <= set(seen)
    assert seen["NMT"].values == {"Command": 1, "Node": 0}
    assert seen["SDO_Request"].labels["Index"] == "0x6041"
    assert seen["RPDO1"].values == {"Controlword": 15, "TargetTorque": -120}
    assert seen["TPDO1"].values == {"Statusword": 0x1237, "PositionActual": -5000}
    assert seen["EMCY"].labels["ErrorCode"] == "ContinuousOverCurrent"
    assert seen["SYNC"].text() == "SYNC"


def test_cia402_frames_the_dbc_does_not_hold_or_that_do_not_fit() -> None:
    dec = Cia402Decoder()
    tpdo3 = dec(frame(0x381, bytes(6)))
    assert tpdo3.error == "unknown_id" and "TPDO3 of node 1" in tpdo3.detail
    # The exact reasons: a function of some node's, a broadcast one (TIME), no function at
    # all (a node's in the NMT or TIME code: both are node 0's only).
    ids = (0x285 | 0x100, 0x100, 0x785, 0x07F, 0x101, 0x180)
    assert [dec(frame(i, b"\x05")).detail for i in ids] == [
        "0x385 (TPDO3 of node 5) is not in cia402.dbc", "0x100 (TIME) is not in cia402.dbc",
        "0x785 is not in cia402.dbc", "0x07F is not in cia402.dbc",
        "0x101 is not in cia402.dbc", "0x180 is not in cia402.dbc"]
    # A SYNC producer with a counter (0x1019) sends one byte; node guarding's request is a
    # remote frame at the node's heartbeat COB-ID.
    m = frame(0x080, b"\x07")
    sync = dec(m)
    assert (sync.error, sync.name, sync.node, sync.values) == (None, "SYNC", None,
                                                               {"SyncCounter": 7})
    assert sync.text() == "SYNC: SyncCounter=7" and sync.msg is m
    assert sync.as_json("")["signals"] == {"SyncCounter": {"value": 7, "unit": ""}}
    assert dec(frame(0x080, b"\x07\x00")).error == "wrong_length"
    guard = dec(frame(0x705, is_remote_frame=True, dlc=1))
    assert guard.text() == "Heartbeat node 5: request (remote frame, dlc 1)"
    assert dec(frame(0x700, is_remote_frame=True, dlc=1)).error == "remote_frame"
    assert dec(frame(0x705, b"\x85")).error == "out_of_range"  # a guarding reply's toggle bit
    assert dec(frame(0x000, b"\x01\x80")).error == "out_of_range"  # node 128
    short = dec(frame(0x185, b"\x37\x12\x00"))
    assert (short.error, short.name, short.node) == ("wrong_length", "TPDO1", 5)
    assert dec(frame(0x185, is_remote_frame=True, dlc=6)).error == "remote_frame"
    assert dec(can.Message(arbitration_id=0x185, data=bytes(6))).error == "unknown_id"
    # 0x711: a CANopen heartbeat of node 17, or sarcd's ControllerStatus of axis 1 (8 bytes).
    hb = dec(frame(0x711, b"\x7f"))
    assert (hb.name, hb.node, hb.labels["NmtState"]) == ("Heartbeat", 17, "PreOperational")
    own = dec(frame(0x711, bytes([2, 0, 0, 0, 0, 0, 0, 0])))
    assert (own.name, own.node, own.labels["State"]) == ("ControllerStatus", 1, "Running")
    master = dec(frame(0x77F, b"\x05"))
    assert (master.name, master.node) == ("MasterHeartbeat", 127)


def test_odrive_frames_decode_as_odrives_dbc_reads_them() -> None:
    dec = ODriveDecoder()
    sent = {"Heartbeat": {"Axis_Error": 0x1040, "Axis_State": 8, "Procedure_Result": 0,
                          "Trajectory_Done_Flag": 1},
            "Get_Encoder_Estimates": {"Pos_Estimate": 1.25, "Vel_Estimate": -0.5},
            "Set_Input_Torque": {"Input_Torque": 0.375}}
    got = {}
    for name, values in sent.items():
        ref = OUR_ODRIVE_DBC.get_message_by_name(name)
        m = frame(4 << odrive.CMD_BITS | ref.frame_id, ref.encode(values))
        got[name] = d = dec(m)
        assert (d.error, d.name, d.node) == (None, name, 4)
        assert d.values == values
        for ref_name, ref_values in odrive_references(m):
            assert (ref_name, d.values) == (name, pytest.approx(ref_values))
    assert got["Heartbeat"].labels["Axis_State"] == "CLOSED_LOOP_CONTROL"
    assert got["Heartbeat"].labels["Axis_Error"] == "MISSING_INPUT|CURRENT_LIMIT_VIOLATION"
    req = dec(frame(4 << 5 | 0x09, is_remote_frame=True, dlc=8))
    assert (req.error, req.name, req.node) == (None, "Get_Encoder_Estimates", 4)
    assert req.text() == "Get_Encoder_Estimates node 4: request (remote frame, dlc 8)"
    assert req.as_json("")["request"] is True
    assert dec(frame(4 << 5 | 0x1F, bytes(8))).error == "unknown_id"
    assert dec(frame(4 << 5 | 0x09, bytes(4))).error == "wrong_length"


def test_sarcds_own_frames_are_taken_from_the_sessions_axes_only_when_it_names_them() -> None:
    """0x721 with 8 bytes: an ODrive of node 57's heartbeat, or sarcd's ControllerTelemetry
    of axis 1. Without axes to go by it is taken for sarcd's; with --config's, by them."""
    hb = OUR_ODRIVE_DBC.get_message_by_name("Heartbeat").encode(
        {"Axis_Error": 0, "Axis_State": 8, "Procedure_Result": 0, "Trajectory_Done_Flag": 0})
    m = frame(57 << odrive.CMD_BITS | 0x01, hb)
    assert m.arbitration_id == 0x721
    assert (ODriveDecoder()(m).name, ODriveDecoder()(m).node) == ("ControllerTelemetry", 1)
    assert (ODriveDecoder(own_nodes=[1])(m).name, ODriveDecoder(own_nodes=[1])(m).node) == (
        "ControllerTelemetry", 1)
    theirs = ODriveDecoder(own_nodes=[3])(m)
    assert (theirs.name, theirs.node, theirs.labels["Axis_State"]) == (
        "Heartbeat", 57, "CLOSED_LOOP_CONTROL")
    status = frame(0x713, bytes([2, 0, 0, 0, 0, 0, 0, 0]))  # axis 3's ControllerStatus
    assert Cia402Decoder(own_nodes=[3])(status).name == "ControllerStatus"
    # Not axis 1's: node 19's heartbeat, which has 1 byte.
    assert Cia402Decoder(own_nodes=[1])(status).error == "wrong_length"


def test_an_odrive_dbc_without_the_error_table_is_a_usage_error(tmp_path: Path,
                                                                 capsys) -> None:
    text = odrive.DBC_PATH.read_text()
    bare = tmp_path / "bare.dbc"
    bare.write_text("\n".join(ln for ln in text.splitlines()
                              if not ln.startswith("VAL_ ") or " Axis_Error " not in ln))
    with pytest.raises(ValueError, match=r"no ODrive\.Error value table on Heartbeat\.Axis_Error"):
        ODriveDecoder(bare)
    assert dump.main(["x.log", "--profile", "odrive", "--dbc", str(bare)]) == 2
    assert "no ODrive.Error value table" in capsys.readouterr().err


def record(profile: str, path: Path) -> list[can.Message]:
    """A 1.5 s session of the real daemon with the emulated drive, every frame on the bus
    written as a candump -L log."""
    ch = new_channel()
    tap = can.Bus(interface="virtual", channel=ch)
    with drive_side(profile, ch):
        rc, d = run_daemon(profile, ch, duration=1.5)
    assert rc == 0 and d.summary()["state"] == "Stopped", d.summary()
    frames = []
    while (m := tap.recv(timeout=0)) is not None:
        frames.append(m)
    tap.shutdown()
    path.write_text("".join(format_line(m, "vcan0") + "\n" for m in frames))
    return frames


@pytest.fixture(scope="module", params=["cia402", "odrive"])
def session(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
            ) -> tuple[str, Path, list[can.Message]]:
    path = tmp_path_factory.mktemp(request.param) / "session.log"
    return request.param, path, record(request.param, path)


def dumped(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, list[dict]]:
    rc = dump.main(list(argv))
    out = capsys.readouterr().out
    return rc, [json.loads(ln) for ln in out.splitlines()] if rc == 0 else []


EXPECTED = {"cia402": {"NMT", "SYNC", "SDO_Request", "SDO_Response", "RPDO1", "TPDO1", "TPDO2",
                       "Heartbeat", "MasterHeartbeat"},
            "odrive": {"Heartbeat", "Get_Encoder_Estimates", "Set_Input_Torque",
                       "Set_Axis_State"}}


def test_a_daemon_session_decodes_whole_in_its_profile(session, capsys) -> None:
    profile, path, frames = session
    rc, objs = dumped(capsys, str(path), "--profile", profile, "--json")
    assert rc == 0 and len(objs) == len(frames) > 0
    assert [o for o in objs if "error" in o] == []
    names = {o["message"] for o in objs}
    assert EXPECTED[profile] | OWN <= names
    node = NODE[profile]
    assert {o["node"] for o in objs if o["message"] not in ("NMT", "SYNC", "MasterHeartbeat")} \
        == {node}
    # Each frame of the profile's DBC, as cantools reads it with that DBC.
    db = cantools.database.load_file(str(cia402.DBC_PATH))
    for m, o in zip(frames, objs, strict=True):
        if o["message"] in OWN or o.get("request"):
            continue
        if profile == "cia402":
            ref = db.get_message_by_frame_id(cia402_template(m.arbitration_id))
            refs = [(ref.name, ref.decode(bytes(m.data), decode_choices=False))]
        else:
            refs = odrive_references(m)
        values = {k: v["value"] for k, v in o["signals"].items()}
        for ref_name, ref_values in refs:
            assert (ref_name, values) == (o["message"], pytest.approx(ref_values))
    # The same frames in sarcd's native scheme are mostly not sarcd's: the profile matters.
    rc, native = dumped(capsys, str(path), "--json")
    assert rc == 0 and sum("error" in o for o in native) > len(native) // 4


def test_filters_and_stats_in_a_profile(session, capsys) -> None:
    profile, path, frames = session
    name = "TPDO1" if profile == "cia402" else "Get_Encoder_Estimates"
    _, everything = dumped(capsys, str(path), "--profile", profile, "--json")
    rc, only = dumped(capsys, str(path), "--profile", profile, "--json", "--filter", name)
    assert rc == 0 and len(only) == sum(o["message"] == name for o in everything) > 0
    assert {o["message"] for o in only} == {name}
    node = NODE[profile]
    rc, by_node = dumped(capsys, str(path), "--profile", profile, "--json",
                         "--filter", f"node={node}")
    assert rc == 0 and len(by_node) == sum(o["node"] == node for o in everything)
    assert {o["message"] for o in by_node} >= OWN
    rc, stats = dumped(capsys, str(path), "--profile", profile, "--json", "--quiet", "--stats")
    report = stats[0]["stats"]
    assert rc == 0 and report["frames"] == len(frames) and report["errors"] == {}
    assert report["messages"][f"{name}[{node}]"]["count"] == len(only)


def test_options_that_read_native_frames_are_refused_in_a_profile(session, tmp_path: Path,
                                                                   capsys) -> None:
    profile, path, _ = session
    capsys.readouterr()
    for flag, *rest in (("--top",), ("--plot", str(tmp_path / "fig"))):
        assert dump.main([str(path), "--profile", profile, flag, *rest]) == 2
        assert (f"{flag} reads sarcd's native frames; with --profile {profile}, use --stats"
                in capsys.readouterr().err)
    assert not (tmp_path / "fig").exists()
    other = "odrive" if profile == "cia402" else "cia402"
    cfg = tmp_path / "sarcd.yaml"
    cfg.write_text(f"link:\n  kind: {profile}\nbus:\n  node_id: {NODE[profile]}\n")
    capsys.readouterr()
    assert dump.main([str(path), "--config", str(cfg), "--profile", other]) == 2
    assert f"--profile {other}, but the --config's link.kind is {profile}" in \
        capsys.readouterr().err
    rc, objs = dumped(capsys, str(path), "--config", str(cfg), "--json")
    assert rc == 0 and [o for o in objs if "error" in o] == []
    with pytest.raises(SystemExit) as usage:
        dump.main([str(path), "--profile", "canopen"])
    assert usage.value.code == 2 and "invalid choice: 'canopen'" in capsys.readouterr().err
