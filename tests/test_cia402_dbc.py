"""dbc/cia402.dbc agrees with dbc/cia402.eds: the PDO frames' IDs, lengths and signal layouts are
the EDS default COB-IDs and mappings of node 1, and cantools decodes the frames python-canopen
builds."""

from __future__ import annotations

from pathlib import Path

import canopen
import cantools
import pytest
from canopen.objectdictionary.datatypes import SIGNED_TYPES

from sarcd.link.cia402 import DEFAULT_EDS

DBC = Path(__file__).resolve().parent.parent / "dbc" / "cia402.dbc"
db = cantools.database.load_file(str(DBC))
NET = canopen.Network()
NODE = canopen.RemoteNode(1, str(DEFAULT_EDS))
NET.add_node(NODE)
NODE.tpdo.read(from_od=True)
NODE.rpdo.read(from_od=True)


@pytest.mark.parametrize(("name", "pdo"), [("TPDO1", NODE.tpdo[1]), ("TPDO2", NODE.tpdo[2]),
                                           ("RPDO1", NODE.rpdo[1])])
def test_pdo_frames_match_the_eds_default_mapping(name: str, pdo) -> None:
    msg = db.get_message_by_name(name)
    assert msg.frame_id == pdo.cob_id
    assert msg.length * 8 == sum(v.length for v in pdo)
    layout = [(s.start, s.length, s.is_signed, s.scale, s.offset) for s in msg.signals]
    expected = [(v.offset, v.length, v.od.data_type in SIGNED_TYPES, 1, 0) for v in pdo]
    assert layout == expected


def test_service_frames_are_the_predefined_connection_set_of_node_1() -> None:
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids["NMT"] == 0x000 and ids["SYNC"] == NODE.object_dictionary[0x1005].default
    assert ids["EMCY"] == NODE.object_dictionary[0x1014].default == 0x081
    assert (ids["SDO_Request"], ids["SDO_Response"]) == (0x601, 0x581)
    assert ids["Heartbeat"] == 0x701 and db.get_message_by_name("SYNC").length == 0


def test_cantools_decodes_a_tpdo_as_python_canopen_does() -> None:
    pdo = NODE.tpdo[1]
    pdo["Statusword"].raw = 0x1237
    pdo["Position actual value"].raw = -123456
    assert db.decode_message(pdo.cob_id, bytes(pdo.data)) == {
        "Statusword": 0x1237, "PositionActual": -123456}
    emcy = db.decode_message(0x081, bytes([0x30, 0x81, 0x11, 0, 0, 0, 0, 0]),
                             decode_choices=True)
    assert str(emcy["ErrorCode"]) == "HeartbeatError" and emcy["ErrorRegister"] == 0x11
