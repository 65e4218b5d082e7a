"""The drive node's faults, counted each time, and what it says when it trips."""

from __future__ import annotations

import logging
import math

import can
import pytest

from drive_emulator.config import DriveParams, EmulatorConfig
from drive_emulator.faults import FaultConfig
from drive_emulator.node import DISABLED, ENABLED, FAULT, DriveNode
from sarcd.frames.states import DriveFault, DriveState
from tests.harness import PROTO
from tests.test_drive_node import cmd, frame


def test_every_watchdog_trip_is_counted_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    bus = can.Bus(interface="virtual", channel="drive-node-exact")
    node = DriveNode(bus, EmulatorConfig())
    with caplog.at_level(logging.INFO, logger="drive-emulator"):
        for k in range(3):
            t = k * 0.1  # under the plant clock's catch-up bound: nothing dropped
            node.handle(cmd(2.0), t)
            assert node.state == ENABLED and node.output_current() == 2.0
            node.tick(t + 0.06)  # 60 ms without a command: past the 50 ms watchdog
            assert node.state == FAULT and node.output_current() == 0.0
            node.handle(cmd(0.0, enable=0), t + 0.07)
            assert node.state == DISABLED
    bus.shutdown()
    assert node.faults == {"CommandTimeout": 3}
    assert [r.getMessage() for r in caplog.records] == [
        "enabled", "fault CommandTimeout: output off until the controller disables and re-enables",
        "fault 1 cleared by disable"] * 3


# -- what the node says and counts, frame by frame ----------------------------------------
class Wire:
    """The node's bus, as a list of what it sent; with ``fail``, every send fails (ENOBUFS)."""

    def __init__(self, fail: bool = False) -> None:
        self.sent: list[can.Message] = []
        self.fail = fail

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail:
            raise can.CanOperationError("No buffer space available")
        self.sent.append(msg)

    def frames(self, name: str) -> list[dict[str, float]]:
        out = [PROTO.decode(m.arbitration_id, bytes(m.data)) for m in self.sent]
        self.sent.clear()
        return [values for n, _node, values in out if n == name]


def wired(**drive: object) -> tuple[DriveNode, Wire]:
    wire = Wire()
    return DriveNode(wire, EmulatorConfig(drive=DriveParams(**drive))), wire  # type: ignore[arg-type]


def on_node(name: str, node: int, **values: float) -> can.Message:
    """A frame of ``name`` with the node field ``node`` (ID & 0x7F0 | node)."""
    msg = frame(name, **values)
    msg.arbitration_id = msg.arbitration_id & 0x7F0 | node
    return msg


def test_drive_status_heartbeat_counts_by_one_and_wraps_at_256() -> None:
    node, wire = wired()
    beats, since = [], []
    node.tick(0.0)  # the first tick beats at once
    assert [f["Heartbeat"] for f in wire.frames("DriveStatus")] == [1]
    for _ in range(299):
        t = node.next_heartbeat
        node.tick(down(t))  # just before the next beat: nothing
        assert wire.frames("DriveStatus") == []
        node.tick(t)  # exactly on it: a beat
        (status,) = wire.frames("DriveStatus")
        beats.append(status["Heartbeat"])
        since.append(status["TimeSinceCommand"])
    assert beats == [k % 256 for k in range(2, 301)]  # 1 at t = 0, ..., 255, 0, 1, ...
    assert node.next_heartbeat == pytest.approx(30.0, rel=1e-9)  # 300 beats at 10 Hz
    assert set(since) == {0.0}  # no command yet


def down(x: float) -> float:
    return math.nextafter(x, -math.inf)


def test_drive_status_reports_time_since_command_in_ms_and_clamps_it() -> None:
    node, wire = wired()
    node.handle(cmd(0.0, enable=0), 0.25)
    for t, ms in ((0.5, 250.0), (6.5, 6250.0), (0.25 + 6.5535, 6553.5), (9.0, 6553.5)):
        node.next_heartbeat = t  # beat now
        node.tick(t)
        (status,) = wire.frames("DriveStatus")
        assert status["TimeSinceCommand"] == pytest.approx(ms, abs=0.05), t
        assert (status["State"], status["FaultCode"]) == (DriveState.Disabled, DriveFault.NoFault)


@pytest.mark.parametrize("plant_current,reported", [
    (3.0, 3.0), (-3.0, -3.0), (70.0, 65.534), (-70.0, -65.534)])
def test_drive_status_measured_current_is_clamped_to_the_frame(plant_current: float,
                                                               reported: float) -> None:
    node, wire = wired()
    node.handle(cmd(0.0, enable=0), 0.0)
    node.plant.current = plant_current  # what the current loop measured (no time passes)
    node.tick(0.0)
    (status,) = wire.frames("DriveStatus")
    assert status["MeasuredCurrent"] == pytest.approx(reported, abs=1e-9)


def test_every_frame_kind_is_counted_exactly() -> None:
    node, wire = wired()
    t = 0.0
    kinds = [
        (frame("Sync", Counter=3), 4),  # the one Sync of every node (node field 0)
        (on_node("Sync", 1, Counter=3), 2),  # a Sync on our own node id
        (cmd(0.0, enable=0), 3),
        (on_node("Sync", 3, Counter=3), 5),  # another drive's
        (on_node("CurrentCommand", 0, Current=1.0, Counter=0, Enable=1), 2),  # node field 0
        (on_node("CurrentCommand", 2, Current=1.0, Counter=0, Enable=1), 3),
        (frame("ControllerStatus", State=2, FaultCode=0, Overruns=0, J_hat=0.0,
               tau_st_hat=0.0), 2),
        (can.Message(arbitration_id=0x555, data=b"\x01"), 3),
        (can.Message(arbitration_id=0x111, data=b"\x01\x02"), 2),
    ]
    for msg, n in kinds:
        for _ in range(n):
            t += 1e-3
            node.handle(msg, t)
    assert dict(node.counts) == {"sync": 6, "command": 3, "other_node": 10,
                                 "rx_ControllerStatus": 2, "bad_unknown_id": 3,
                                 "bad_wrong_length": 2}
    assert [fb["Counter"] for fb in wire.frames("DriveFeedback")] == [3] * 6
    assert node.state == DISABLED and node.setpoint == 0.0  # other nodes' commands: ignored


def test_over_current_trips_one_float_past_the_limit_not_at_it(
        caplog: pytest.LogCaptureFixture) -> None:
    node, wire = wired(overcurrent=5.0)
    node.handle(cmd(5.0), 0.0)  # exactly at the limit (5.0 is exact on the frame's scale)
    assert node.state == ENABLED and node.output_current() == 5.0
    node.on_command({"Current": -5.0, "Counter": 1, "Enable": 1}, 1e-3)
    assert node.state == ENABLED and node.output_current() == -5.0
    with caplog.at_level(logging.WARNING, logger="drive-emulator"):
        node.on_command({"Current": -math.nextafter(5.0, math.inf), "Counter": 2,
                         "Enable": 1}, 2e-3)
    assert (node.state, node.fault, node.setpoint) == (FAULT, DriveFault.OverCurrent, 0.0)
    assert node.output_current() == 0.0 and node.faults == {"OverCurrent": 1}
    assert [r.getMessage() for r in caplog.records] == [
        "fault OverCurrent: output off until the controller disables and re-enables"]
    node.next_heartbeat = 3e-3
    node.tick(3e-3)
    (status,) = wire.frames("DriveStatus")
    assert (status["State"], status["FaultCode"]) == (DriveState.Fault, DriveFault.OverCurrent)
    node.handle(cmd(0.0, enable=0), 4e-3)
    assert (node.state, node.fault, node.setpoint) == (DISABLED, DriveFault.NoFault, 0.0)


def test_a_disable_clears_the_held_set_point() -> None:
    node, _ = wired()
    node.handle(cmd(3.0), 0.0)
    node.handle(cmd(3.0, enable=0), 1e-3)
    assert (node.state, node.setpoint, node.output_current()) == (DISABLED, 0.0, 0.0)


def test_watchdog_trips_after_exactly_watchdog_ms_not_at_it() -> None:
    node, _ = wired()  # 50 ms
    node.handle(cmd(2.0), 0.0)
    node.tick(0.05)  # exactly 50 ms since the command: not late yet
    assert node.state == ENABLED
    node.tick(math.nextafter(0.05, 1.0))
    assert (node.state, node.fault, node.faults) == \
        (FAULT, DriveFault.CommandTimeout, {"CommandTimeout": 1})
    node.handle(cmd(0.0, enable=0), 1.0)
    node.handle(cmd(2.0), 1.0)
    node.tick(1.04)  # the time since the command, not since 0
    assert node.state == ENABLED
    node.tick(1.06)
    assert node.state == FAULT and node.faults == {"CommandTimeout": 2}


@pytest.mark.parametrize("kind,code", [("OverCurrent", DriveFault.OverCurrent),
                                       ("EncoderError", DriveFault.EncoderError)])
def test_an_injected_fault_fires_its_time_after_the_first_enable(kind: str,
                                                                  code: DriveFault) -> None:
    node = DriveNode(Wire(), EmulatorConfig(  # type: ignore[arg-type]
        faults=FaultConfig(fault_at_s=0.5, fault_kind=kind)))
    for k in range(100):  # enabled at 1.0 s, fed every 10 ms
        node.handle(cmd(1.0), 1.0 + 0.01 * k)
        node.tick(1.0 + 0.01 * k + 0.005)
        assert (node.state == FAULT) is (k >= 50), k  # 1.5 s: 0.5 s after the enable
    assert (node.fault, dict(node.faults)) == (code, {kind: 1})


def test_an_injected_fault_never_trips_a_disabled_drive() -> None:
    node = DriveNode(Wire(), EmulatorConfig(  # type: ignore[arg-type]
        faults=FaultConfig(fault_at_s=0.5, fault_kind="OverCurrent")))
    node.handle(cmd(1.0), 1.0)
    node.handle(cmd(0.0, enable=0), 1.1)
    node.tick(2.0)
    assert node.state == DISABLED and node.faults == {}
