"""The emulated ODrive's frames on a virtual bus, on a clock the test sets (no threads, no
wall-clock rates; the ``clocked`` fixture of tests.odrive_harness): schedules, RTR answers,
echoes, the watchdog's feeding."""

from __future__ import annotations

import struct
from collections import Counter

import can
import pytest

from drive_emulator.odrive_state import CLOSED_LOOP_CONTROL, IDLE, WATCHDOG_TIMER_EXPIRED
from sarcd.frames.odrive import odrive_protocol

PROTO = odrive_protocol()


def test_cyclic_messages_follow_their_periods_down_to_1_ms(clocked):
    c = clocked(heartbeat_ms=100.0, encoder_ms=1.0, iq_ms=5.0, torques_ms=20.0)
    c.run_until(0.9995)
    n = Counter(name for name, _ in c.received())
    # Due at 0, P, 2P, ... within the first second
    assert n == {"Heartbeat": 10, "Get_Encoder_Estimates": 1000, "Get_Iq": 200,
                 "Get_Torques": 50}


def test_heartbeat_carries_state_error_result_and_trajectory_done(clocked):
    c = clocked(heartbeat_ms=10.0, encoder_ms=0.0)
    c.run_until(0.001)
    assert c.received() == [("Heartbeat", {"Axis_Error": 0, "Axis_State": IDLE,
                                           "Procedure_Result": 0, "Trajectory_Done_Flag": 1})]
    c.send("Set_Axis_State", Axis_Requested_State=3)  # a calibration: not emulated
    c.run_until(0.0125)
    hb = [v for name, v in c.received() if name == "Heartbeat"][-1]
    assert (hb["Axis_State"], hb["Procedure_Result"]) == (IDLE, 13)  # INVALID_STATE


def test_streamed_estimates_move_under_torque_and_iq_follows_the_torque_constant(clocked):
    c = clocked(heartbeat_ms=0.0, encoder_ms=1.0, iq_ms=1.0, torques_ms=1.0)
    c.arm()
    c.send("Set_Input_Torque", Input_Torque=0.4)
    c.run_until(0.3)
    frames = c.received()
    est = [v for name, v in frames if name == "Get_Encoder_Estimates"]
    iq = [v for name, v in frames if name == "Get_Iq"][-1]
    tq = [v for name, v in frames if name == "Get_Torques"][-1]
    assert est[-1]["Pos_Estimate"] > est[0]["Pos_Estimate"] + 0.001
    assert est[-1]["Vel_Estimate"] > 0.0
    kt = c.axis.cfg.axis.torque_constant
    assert iq["Iq_Setpoint"] == pytest.approx(0.4 / kt, rel=1e-5)
    assert tq["Torque_Target"] == pytest.approx(0.4, rel=1e-6)
    assert tq["Torque_Estimate"] == pytest.approx(0.4, rel=1e-5)


@pytest.mark.parametrize("how", ["rtr", "empty data frame"])
def test_get_messages_are_answered_on_their_own_id(clocked, how):
    c = clocked(heartbeat_ms=0.0, encoder_ms=0.0)
    for name in ("Get_Encoder_Estimates", "Get_Error", "Get_Iq", "Get_Torques"):
        if how == "rtr":
            c.send(name, rtr=True)
        else:
            c.send(name, data=b"")
    c.run_until(0.001)
    assert [name for name, _ in c.received()] == ["Get_Encoder_Estimates", "Get_Error",
                                                  "Get_Iq", "Get_Torques"]


def test_a_four_byte_set_axis_state_is_accepted_as_the_firmware_does(clocked):
    c = clocked()
    c.send("Set_Controller_Mode", Control_Mode=1, Input_Mode=1)
    c.send("Set_Axis_State", data=struct.pack("<I", CLOSED_LOOP_CONTROL))
    c.run_until(0.001)
    assert c.axis.axis.state == CLOSED_LOOP_CONTROL
    assert c.axis.counts["odd_length"] == 1


def test_every_command_feeds_the_watchdog_and_echoes_do_not(clocked):
    c = clocked(heartbeat_ms=0.0, encoder_ms=0.0, enable_watchdog=True, watchdog_timeout=0.1)
    c.arm()
    for _ in range(10):  # 0.5 s of Set_Limits every 50 ms: fed
        c.send("Set_Limits", Velocity_Limit=10.0, Current_Limit=40.0)
        c.run_until(c.now + 0.05)
    assert c.axis.axis.state == CLOSED_LOOP_CONTROL
    echo = PROTO["Get_Encoder_Estimates"].encode({"Pos_Estimate": 0.0, "Vel_Estimate": 0.0})
    for _ in range(4):  # an estimate frame with data is a drive's, not a message to the axis
        c.send("Get_Encoder_Estimates", data=echo)
        c.run_until(c.now + 0.05)
    assert c.axis.axis.state == IDLE
    assert c.axis.axis.disarm_reason == WATCHDOG_TIMER_EXPIRED
    assert c.axis.counts["echo"] >= 2


def test_frames_for_other_nodes_are_not_ours(clocked):
    c = clocked(heartbeat_ms=0.0, encoder_ms=0.0)
    c.host.send(can.Message(arbitration_id=PROTO.frame_id("Estop", 5), data=b"",
                            is_extended_id=False))
    c.arm()
    c.run_until(0.01)
    assert c.axis.axis.state == CLOSED_LOOP_CONTROL and c.axis.axis.axis_error == 0
