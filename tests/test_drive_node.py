"""The emulated drive with injected time: feedback, zero-order hold, watchdog, latching."""

from __future__ import annotations

import can
import pytest

from drive_emulator.config import DriveParams, EmulatorConfig
from drive_emulator.node import DISABLED, ENABLED, FAULT, DriveNode
from tests.harness import PROTO, Spy, new_channel


def frame(name: str, **values: float) -> can.Message:
    fid, data = PROTO.encode(name, values)
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def cmd(current: float, enable: int = 1, counter: int = 0) -> can.Message:
    return frame("CurrentCommand", Current=current, Counter=counter, Enable=enable)


@pytest.fixture()
def rig():
    ch = new_channel()
    bus = can.Bus(interface="virtual", channel=ch)
    spy = Spy(ch)
    node = DriveNode(bus, EmulatorConfig())
    yield node, spy
    bus.shutdown()
    spy.bus.shutdown()


def test_sync_answered_with_feedback_echoing_counter(rig) -> None:
    node, spy = rig
    node.handle(frame("Sync", Counter=42), 0.0)
    (name, fb), = spy.frames()
    assert name == "DriveFeedback" and fb["Counter"] == 42
    assert fb["Position"] == 0 and fb["Enabled"] == 0 and fb["Fault"] == 0


def test_disabled_drive_ignores_setpoints(rig) -> None:
    node, _ = rig
    node.handle(cmd(10.0, enable=0), 0.0)
    node.handle(frame("Sync", Counter=1), 0.5)
    assert node.state == DISABLED and node.plant.motor.q == 0.0


def test_zero_order_hold_moves_the_motor(rig) -> None:
    node, spy = rig
    node.handle(cmd(5.0), 0.0)
    for k in range(1, 11):  # keep the watchdog fed
        node.handle(cmd(5.0, counter=k), 0.02 * k)
    node.handle(frame("Sync", Counter=7), 0.2)
    fb = [v for n, v in spy.frames() if n == "DriveFeedback"][-1]
    assert node.state == ENABLED and fb["Enabled"] == 1
    # 5 A against 1.67 A breakaway and 17.5 A s/rad damping: about 0.02 rad in 0.2 s.
    assert 30 < fb["Position"] < 80 and fb["Velocity"] > 0.1


def test_watchdog_trips_and_latches_until_disable(rig) -> None:
    node, spy = rig
    node.handle(cmd(3.0), 0.0)
    node.tick(0.049)
    assert node.state == ENABLED
    node.tick(0.051)
    assert node.state == FAULT and node.output_current() == 0.0
    assert node.faults["CommandTimeout"] == 1
    node.handle(cmd(3.0), 0.12)  # re-enable without disabling: stays latched
    assert node.state == FAULT
    node.tick(0.15)  # the next heartbeat reports the latched fault (inside a fed watchdog)
    assert node.state == FAULT and node.output_current() == 0.0
    status = [v for n, v in spy.frames() if n == "DriveStatus"]
    assert [(s["State"], s["FaultCode"]) for s in status] == [(1, 0), (2, 1)]
    node.handle(cmd(0.0, enable=0), 0.16)
    assert node.state == DISABLED
    node.handle(cmd(1.0), 0.17)
    assert node.state == ENABLED


def test_heartbeat_reports_state_and_fault(rig) -> None:
    node, spy = rig
    node.handle(cmd(3.0), 0.0)
    node.tick(0.2)  # watchdog fires, then the heartbeat reports it
    node.tick(0.31)
    status = [v for n, v in spy.frames() if n == "DriveStatus"]
    assert status[-1]["State"] == 2 and status[-1]["FaultCode"] == 1
    assert status[-1]["TimeSinceCommand"] == pytest.approx(310.0, abs=0.1)


def test_overcurrent_trips_when_configured() -> None:
    ch = new_channel()
    bus = can.Bus(interface="virtual", channel=ch)
    node = DriveNode(bus, EmulatorConfig(drive=DriveParams(overcurrent=5.0)))
    node.handle(cmd(4.0), 0.0)
    assert node.state == ENABLED
    node.handle(cmd(6.0), 0.001)
    assert node.state == FAULT and node.faults["OverCurrent"] == 1
    bus.shutdown()


def test_bad_and_foreign_frames_counted(rig) -> None:
    node, spy = rig
    node.handle(can.Message(arbitration_id=0x555, data=b"\x01"), 0.0)
    node.handle(can.Message(arbitration_id=0x111, data=b"\x01\x02"), 0.0)
    node.handle(can.Message(arbitration_id=0x103, data=b"\x01"), 0.0)  # Sync for node 3
    assert node.counts["bad_unknown_id"] == 1 and node.counts["bad_wrong_length"] == 1
    assert node.counts["other_node"] == 1 and spy.frames() == []
