"""The native link's frames out, exactly (sarcd/link/native.py): IDs, flags, heartbeat values.

Checked against the DBC as cantools reads it, not against our own codec's tables. The DBC
gives each message with node 1 (0x111: function 0x110, node 1); node n is function | n.
"""

from __future__ import annotations

import math

import cantools
import pytest

from sarcd.frames.native import Protocol
from sarcd.link.native import DRIVE_HEARTBEAT_MAX_HZ, NativeLink, native_frames
from tests.test_drive_node_exact import Wire

PROTO = Protocol()
DB = cantools.database.load_file(str(PROTO.dbc_path))


def as_node_1(can_id: int) -> int:
    return can_id & ~0xF | 1 if can_id & ~0xF != 0x100 else can_id


def link(nodes=(2,), fail: bool = False) -> tuple[NativeLink, Wire, list[tuple]]:
    wire, warned = Wire(fail), []
    lk = NativeLink(wire, dict.fromkeys(nodes, 16384), clock=lambda: 0.0,  # type: ignore[arg-type]
                    send_timeout=0.0, status_rate_hz=10.0, warn=lambda *a: warned.append(a))
    wire.sent.clear()
    return lk, wire, warned


def test_native_frames_are_the_dbc_ids_of_each_node_with_their_lengths_and_rates() -> None:
    m = {msg.name: msg for msg in DB.messages}
    fn = {name: msg.frame_id & ~0xF for name, msg in m.items()}
    got = [(f.can_id, f.dlc, f.per_cycle, f.rate_hz) for f in native_frames(PROTO, [1, 5], 25.0)]
    want = [(m["Sync"].frame_id, m["Sync"].length, 1.0, 0.0)]
    for n in (1, 5):
        want += [(fn["CurrentCommand"] | n, m["CurrentCommand"].length, 1.0, 0.0),
                 (fn["DriveFeedback"] | n, m["DriveFeedback"].length, 1.0, 0.0),
                 (fn["ControllerStatus"] | n, m["ControllerStatus"].length, 0.0, 25.0),
                 (fn["DriveStatus"] | n, m["DriveStatus"].length, 0.0,
                  DRIVE_HEARTBEAT_MAX_HZ)]
    assert got == want
    assert m["Sync"].frame_id == 0x100  # node field 0: the one Sync every drive answers


def test_every_frame_sent_is_a_standard_id_data_frame() -> None:
    lk, wire, _ = link()
    lk.start_cycle(3)
    lk.command(2, 1.5, True)
    lk.heartbeat(2, 2, 0, 0, {})
    lk.disarm()
    assert len(wire.sent) == 4
    assert all(m.is_extended_id is False and not m.is_remote_frame for m in wire.sent)
    names = [DB.get_message_by_frame_id(as_node_1(m.arbitration_id)).name for m in wire.sent]
    assert names == ["Sync", "CurrentCommand", "ControllerStatus", "CurrentCommand"]


def test_a_failed_send_is_counted_and_warned_with_the_frame_s_name() -> None:
    lk, _, warned = link(fail=True)
    lk.start_cycle(0)
    lk.command(2, 1.0, True)
    lk.heartbeat(2, 2, 0, 0, {})
    assert lk.send_errors == 3
    assert [(w[0], w[1], w[2]) for w in warned] == [
        ("send", "send %s failed: %s", "Sync"),
        ("send", "send %s failed: %s", "CurrentCommand"),
        ("send", "send %s failed: %s", "ControllerStatus")]


def status(wire: Wire) -> dict[str, float]:
    (msg,) = wire.sent
    wire.sent.clear()
    assert msg.arbitration_id == 0x712  # node 2's ControllerStatus
    return DB.decode_message(as_node_1(msg.arbitration_id), msg.data)


@pytest.mark.parametrize("given,sent", [(1.25, 1.25), (40.0, 32.767), (-40.0, -32.767),
                                        (32.767, 32.767), (-32.767, -32.767),
                                        (math.nan, 0.0), (math.inf, 0.0), (-math.inf, 0.0)])
def test_the_heartbeat_s_estimates_are_clipped_to_the_frame_and_non_finite_sent_as_zero(
        given: float, sent: float) -> None:
    lk, wire, _ = link()
    lk.heartbeat(2, 2, 0, 0, {"J_hat": given, "tau_st_hat": -given})
    s = status(wire)
    assert s["J_hat"] == pytest.approx(sent, abs=5e-4)
    assert s["tau_st_hat"] == pytest.approx(-sent if sent else 0.0, abs=5e-4)


def test_a_law_without_those_estimates_sends_zero_and_the_overruns_saturate() -> None:
    lk, wire, _ = link()
    lk.heartbeat(2, 3, 5, 70_000, {"Kp": 9.0})  # e.g. PD: no J_hat, no tau_st_hat
    s = status(wire)
    assert s["J_hat"] == 0.0 and s["tau_st_hat"] == 0.0
    assert s["Overruns"] == 65535
    lk.heartbeat(2, 3, 5, 65535, {"tau_st_hat": 0.5})
    s = status(wire)
    assert s["Overruns"] == 65535 and s["tau_st_hat"] == pytest.approx(0.5, abs=5e-4)
    assert s["State"] == "Fault" and s["FaultCode"] == "ControllerConflict"  # 3 and 5 in the DBC
