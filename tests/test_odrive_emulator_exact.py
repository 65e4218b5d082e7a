"""The emulated ODrive axis read back exactly, frame by frame, on a clock the test sets: what
each command sets, which frames it drops and why (each counted under its own name), the
payloads against cantools, the drive's timer grid after a stall, injected errors, and the
serving loop's own bounds. Each axis is built inside its test, so a change to how one is built
shows in the tests that read it."""

from __future__ import annotations

import logging
import math
import struct
from collections import Counter

import can
import pytest

from drive_emulator.odrive import ODriveConfig
from drive_emulator.odrive_state import (
    CLOSED_LOOP_CONTROL,
    DISARMED,
    DRV_FAULT,
    ESTOP_REQUESTED,
    IDLE,
    POSITION_CONTROL,
    VELOCITY_CONTROL,
)
from sarcd.frames.odrive import odrive_protocol
from tests.harness import refuse_sends
from tests.odrive_harness import frame

PROTO = odrive_protocol()
MISSING_INPUT = 0x40  # ODrive.Error, as named in the DBC's value table
LOGGER = "drive-emulator.odrive"


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


# -- configuration and construction ----------------------------------------------------------
@pytest.mark.parametrize("name", ["heartbeat_ms", "encoder_ms", "iq_ms", "torques_ms"])
def test_a_period_below_the_drive_tick_is_refused_and_off_or_one_tick_is_taken(name):
    with pytest.raises(ValueError) as err:
        ODriveConfig(**{name: 0.5})
    assert str(err.value) == f"{name}: the drive's tick is 1 ms; 0 (off) or at least 1"
    assert getattr(ODriveConfig(**{name: 0.0}), name) == 0.0
    assert getattr(ODriveConfig(**{name: 1.0}), name) == 1.0


def test_an_axis_starts_with_its_ids_its_periods_in_seconds_and_its_clock(clocked):
    c = clocked(start=2.5, heartbeat_ms=100.0, encoder_ms=0.0, iq_ms=5.0, torques_ms=0.0)
    a = c.axis
    assert a.ids == {name: 4 << 5 | m.cmd for name, m in PROTO.messages.items()}
    assert a.periods == pytest.approx({"Heartbeat": 0.1, "Get_Iq": 0.005}, rel=1e-15)
    assert a.next_due == {"Heartbeat": 0.0, "Get_Iq": 0.0}
    assert a.axis.last_feed == 2.5  # the watchdog counts from the axis's start
    assert a.axis.p == a.cfg.axis and a.plant.p == a.cfg.plant
    assert a.silent == set() and a.counts == Counter()
    assert a.plant_clock.t is None


def test_position_and_velocity_are_the_encoder_count_centre_and_the_tracker_in_turns(clocked):
    c = clocked(position_offset=0.25)
    cpr = c.axis.cfg.plant.encoder.counts_per_rev
    assert c.axis.position() == pytest.approx(0.5 / cpr + 0.25, rel=1e-12)
    c.arm()
    c.send("Set_Controller_Mode", Control_Mode=1, Input_Mode=1)
    c.send("Set_Input_Torque", Input_Torque=0.4)
    c.run_until(0.3)
    q, vel = c.axis.plant.feedback().counts, c.axis.plant.tracker.vel
    assert q > 100 and vel > 0.3
    assert c.axis.position() == pytest.approx((q + 0.5) / cpr + 0.25, rel=1e-12)
    assert c.axis.velocity() == pytest.approx(vel / (2.0 * math.pi), rel=1e-12)


# -- each command, and what it leaves on the axis --------------------------------------------
@pytest.mark.parametrize("name, values, expect", [
    ("Set_Input_Torque", {"Input_Torque": 0.375}, {"input_torque": 0.375}),
    ("Set_Input_Pos", {"Input_Pos": -1.25, "Vel_FF": 0.25, "Torque_FF": -0.125},
     {"input_pos": -1.25, "input_vel": 0.25, "input_torque": -0.125}),
    ("Set_Input_Vel", {"Input_Vel": 2.5, "Input_Torque_FF": 0.0625},
     {"input_vel": 2.5, "input_torque": 0.0625}),
    ("Set_Pos_Gain", {"Pos_Gain": 12.5}, {"pos_gain": 12.5}),
    ("Set_Vel_Gains", {"Vel_Gain": 0.75, "Vel_Integrator_Gain": 1.5},
     {"vel_gain": 0.75, "vel_integrator_gain": 1.5}),
    ("Set_Limits", {"Velocity_Limit": 3.0, "Current_Limit": 12.0},
     {"vel_limit": 3.0, "current_limit": 12.0}),
    ("Set_Controller_Mode", {"Control_Mode": VELOCITY_CONTROL, "Input_Mode": 3},
     {"control_mode": VELOCITY_CONTROL, "input_mode": 3}),
], ids=lambda v: v if isinstance(v, str) else "")
def test_each_command_sets_the_fields_it_names_and_is_counted(clocked, name, values, expect):
    c = clocked(start=1.0)
    s = c.axis.axis
    assert all(getattr(s, k) != v for k, v in expect.items())  # a change the test can see
    c.axis.handle(frame(name, **values), 1.25)
    assert {k: getattr(s, k) for k in expect} == pytest.approx(expect, abs=1e-12)
    assert c.axis.counts == {name: 1}
    assert s.last_feed == 1.25 and s.state == IDLE


def test_arming_and_a_mode_change_hold_the_position_the_encoder_reads(clocked):
    c = clocked(position_offset=0.25)
    s = c.axis.axis
    c.axis.handle(frame("Set_Controller_Mode", Control_Mode=POSITION_CONTROL, Input_Mode=1),
                  0.001)
    c.axis.handle(frame("Set_Axis_State", Axis_Requested_State=CLOSED_LOOP_CONTROL), 0.002)
    assert s.state == CLOSED_LOOP_CONTROL
    assert s.input_pos == c.axis.position() and s.input_pos > 0.25
    c.axis.handle(frame("Set_Input_Pos", Input_Pos=1.0, Vel_FF=0.0, Torque_FF=0.0), 0.003)
    assert s.input_pos == 1.0
    c.axis.handle(frame("Set_Controller_Mode", Control_Mode=POSITION_CONTROL, Input_Mode=1),
                  0.004)
    assert s.input_pos == c.axis.position() and s.input_pos < 0.3


def test_estop_disarms_and_clear_errors_clears_both_error_words(clocked):
    c = clocked()
    c.arm()
    c.axis.handle(frame("Estop", data=b""), 0.01)
    s = c.axis.axis
    assert (s.state, s.procedure_result) == (IDLE, DISARMED)
    assert (s.active_errors, s.disarm_reason) == (ESTOP_REQUESTED, ESTOP_REQUESTED)
    c.axis.handle(frame("Clear_Errors", Identify=0), 0.02)
    assert (s.active_errors, s.disarm_reason) == (0, 0)
    assert c.axis.counts["Estop"] == 1 and c.axis.counts["Clear_Errors"] == 1


def test_a_state_change_is_logged_by_name_and_a_command_that_changes_none_is_not(clocked,
                                                                                caplog):
    c = clocked()
    caplog.set_level(logging.INFO, logger=LOGGER)
    c.axis.handle(frame("Set_Controller_Mode", Control_Mode=1, Input_Mode=1), 0.001)
    c.axis.handle(frame("Set_Limits", Velocity_Limit=3.0, Current_Limit=12.0), 0.002)
    assert caplog.messages == []
    c.axis.handle(frame("Set_Axis_State", Axis_Requested_State=CLOSED_LOOP_CONTROL), 0.003)
    c.axis.handle(frame("Set_Axis_State", Axis_Requested_State=IDLE), 0.004)
    assert caplog.messages == ["node 4: state IDLE -> CLOSED_LOOP_CONTROL",
                               "node 4: state CLOSED_LOOP_CONTROL -> IDLE"]


# -- frames dropped, each for its own reason -------------------------------------------------
def test_another_nodes_frame_and_an_extended_frame_touch_nothing(clocked):
    c = clocked(start=1.0)
    c.axis.handle(frame("Estop", node=5, data=b""), 2.0)
    c.axis.handle(frame("Estop", data=b"", extended=True), 2.0)
    assert c.axis.axis.active_errors == 0 and c.axis.axis.last_feed == 1.0
    assert c.axis.plant_clock.t is None and c.axis.counts == Counter()


def test_a_drive_to_host_frame_with_data_is_an_echo_the_plant_sees_and_the_watchdog_not(clocked):
    c = clocked(start=1.0)
    c.axis.handle(frame("Heartbeat", data=bytes(8)), 2.0)
    c.axis.handle(frame("Get_Iq", data=bytes(8)), 2.0625)
    assert c.axis.counts == {"echo": 2}
    assert c.axis.axis.last_feed == 1.0
    assert c.axis.plant_clock.t == 2.0625  # the plant was brought to each frame's time
    assert c.host.recv(timeout=0) is None


def test_an_unknown_command_id_feeds_the_watchdog_and_is_counted(clocked):
    c = clocked(start=1.0)
    for now in (2.0, 2.01):
        c.axis.handle(can.Message(arbitration_id=4 << 5 | 0x1F, data=bytes(8),
                                  is_extended_id=False), now)
    assert c.axis.counts == {"unsupported": 2}
    assert c.axis.axis.last_feed == 2.01


def test_a_command_without_a_handler_is_counted_not_applied(clocked):
    c = clocked()
    del c.axis._handlers["Set_Pos_Gain"]  # a message the DBC gains before the emulator does
    c.axis.handle(frame("Set_Pos_Gain", Pos_Gain=12.5), 0.5)
    c.axis.handle(frame("Set_Pos_Gain", Pos_Gain=12.5), 0.5)
    assert c.axis.counts == {"unsupported": 2}
    assert c.axis.axis.pos_gain == c.axis.cfg.axis.pos_gain and c.axis.axis.last_feed == 0.5


def test_a_remote_frame_of_a_command_with_data_is_refused_and_one_without_data_applied(clocked):
    c = clocked(start=1.0)
    c.axis.handle(frame("Set_Limits", rtr=True), 2.0)
    c.axis.handle(frame("Set_Limits", rtr=True), 2.0)
    assert c.axis.counts == {"bad_rtr": 2}
    assert c.axis.axis.vel_limit == c.axis.cfg.axis.vel_limit
    assert c.axis.axis.last_feed == 2.0
    c.axis.handle(can.Message(arbitration_id=PROTO.frame_id("Estop", 4), is_remote_frame=True,
                              dlc=0, is_extended_id=False), 2.0625)
    assert c.axis.axis.active_errors == ESTOP_REQUESTED
    assert c.axis.counts == {"bad_rtr": 2, "Estop": 1}


def test_a_short_command_reads_its_missing_bytes_as_zero_and_a_long_one_its_own_bytes(clocked):
    c = clocked()
    short = struct.pack("<f", 3.0)  # Velocity_Limit only: Current_Limit reads as 0.0
    c.axis.handle(frame("Set_Limits", data=short), 0.001)
    assert (c.axis.axis.vel_limit, c.axis.axis.current_limit) == (3.0, 0.0)
    long = PROTO["Clear_Errors"].encode({"Identify": 0}) + b"\xff" * 7
    c.axis.handle(frame("Clear_Errors", data=long), 0.002)
    assert c.axis.counts == {"Set_Limits": 1, "Clear_Errors": 1, "odd_length": 2}


# -- what the axis sends ---------------------------------------------------------------------
def test_every_payload_is_the_axis_state_in_float32_as_cantools_decodes_it(clocked):
    c = clocked(heartbeat_ms=0.0, encoder_ms=0.0)
    c.arm()
    c.send("Set_Controller_Mode", Control_Mode=1, Input_Mode=1)
    c.send("Set_Input_Torque", Input_Torque=0.3)
    c.run_until(0.3)
    a, kt = c.axis, c.axis.cfg.axis.torque_constant
    vel = a.velocity()
    assert vel > 0.05 and a.plant.current > 1.0

    def sent(name: str) -> dict[str, float]:
        return PROTO.db.decode_message(a.ids[name] & 0x1F, a.payload(name),
                                       decode_choices=False)

    assert sent("Get_Encoder_Estimates") == {"Pos_Estimate": f32(a.position()),
                                             "Vel_Estimate": f32(vel)}
    assert sent("Get_Iq") == {"Iq_Setpoint": f32(a.axis.iq_setpoint(vel)),
                              "Iq_Measured": f32(a.plant.current)}
    assert sent("Get_Torques") == {"Torque_Target": f32(a.axis.torque_setpoint(vel)),
                                   "Torque_Estimate": f32(kt * a.plant.current)}
    assert sent("Get_Torques")["Torque_Target"] == pytest.approx(0.3, rel=1e-6)
    a.handle(frame("Estop", data=b""), 0.301)
    a.inject_error(MISSING_INPUT)  # idle now: an active error, not a disarm reason
    a.tick(0.302)
    assert sent("Heartbeat") == {"Axis_Error": ESTOP_REQUESTED | MISSING_INPUT,
                                 "Axis_State": IDLE, "Procedure_Result": DISARMED,
                                 "Trajectory_Done_Flag": 1}
    assert sent("Get_Error") == {"Active_Errors": ESTOP_REQUESTED | MISSING_INPUT,
                                 "Disarm_Reason": ESTOP_REQUESTED}


def test_each_request_is_answered_once_on_its_own_standard_id(clocked):
    c = clocked(start=1.0, heartbeat_ms=0.0, encoder_ms=0.0)
    c.axis.handle(frame("Get_Iq", rtr=True), 2.0)
    c.axis.handle(frame("Get_Iq", rtr=True), 2.01)
    for _ in range(2):
        m = c.host.recv(timeout=0)
        assert (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc) == \
            (4 << 5 | 0x14, False, False, 8)
    assert c.host.recv(timeout=0) is None
    assert c.axis.counts == {"rtr_Get_Iq": 2, "tx_Get_Iq": 2}
    assert c.axis.axis.last_feed == 2.01


def test_a_withheld_message_is_counted_and_not_sent(clocked):
    c = clocked(heartbeat_ms=0.0, encoder_ms=0.0)
    c.axis.silent.add("Get_Iq")
    for name in ("Get_Iq", "Get_Error", "Get_Iq"):
        c.axis.handle(frame(name, rtr=True), 0.001)
    assert [PROTO.split(m.arbitration_id)[1] for m in iter(lambda: c.host.recv(timeout=0),
                                                           None)] == [PROTO.cmd["Get_Error"]]
    assert c.axis.counts == {"rtr_Get_Iq": 2, "withheld_Get_Iq": 2, "rtr_Get_Error": 1,
                             "tx_Get_Error": 1}


def test_a_send_the_bus_refuses_is_counted_logged_and_the_axis_goes_on(clocked, monkeypatch,
                                                                        caplog):
    c = clocked(heartbeat_ms=0.0, encoder_ms=0.0)
    refuse_sends(monkeypatch, c.axis.bus)
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    c.axis.handle(frame("Get_Iq", rtr=True), 0.001)
    c.axis.handle(frame("Get_Iq", rtr=True), 0.002)
    c.axis.tick(0.003)
    assert c.axis.counts == {"rtr_Get_Iq": 2, "send_error": 2}
    assert caplog.messages == ["send failed: Transmit buffer full"] * 2


# -- the drive's tick ------------------------------------------------------------------------
def test_the_cyclic_messages_keep_to_the_drive_timer_grid_across_a_stall(clocked):
    c = clocked(heartbeat_ms=125.0, encoder_ms=0.0)
    a = c.axis
    sent = []
    for now in (0.0, 0.0625, 0.125, 0.5, 0.625):
        before = a.counts["tx_Heartbeat"]
        a.tick(now)
        sent.append((a.counts["tx_Heartbeat"] - before, a.next_due["Heartbeat"]))
    # due at 0 and 0.125; 0.25 and 0.375 fall in the stall, 0.5 is met on the dot
    assert sent == [(1, 0.125), (0, 0.125), (1, 0.25), (1, 0.625), (1, 0.75)]


def test_next_event_is_the_earliest_due_message_or_a_poll_without_one(clocked):
    c = clocked(heartbeat_ms=125.0, encoder_ms=10.0)
    c.axis.tick(0.0)
    assert c.axis.next_event() == pytest.approx(0.01, rel=1e-15)
    quiet = clocked(start=3.0, heartbeat_ms=0.0, encoder_ms=0.0)
    assert quiet.axis.next_event() == 3.005


def test_injected_errors_wait_for_the_tick_and_all_of_them_land(clocked, caplog):
    c = clocked(heartbeat_ms=0.0, encoder_ms=0.0)
    c.arm()
    caplog.set_level(logging.INFO, logger=LOGGER)
    c.axis.inject_error(DRV_FAULT)
    c.axis.inject_error(MISSING_INPUT)
    s = c.axis.axis
    assert (s.state, s.active_errors) == (CLOSED_LOOP_CONTROL, 0)
    c.axis.tick(c.now + 0.001)
    assert (s.state, s.procedure_result) == (IDLE, DISARMED)
    assert (s.active_errors, s.disarm_reason) == (DRV_FAULT | MISSING_INPUT, DRV_FAULT)
    assert caplog.messages == ["node 4: injected error DRV_FAULT",
                               "node 4: injected error MISSING_INPUT"]


def test_a_watchdog_disarm_is_logged_once_with_its_reason(clocked, caplog):
    c = clocked(heartbeat_ms=0.0, encoder_ms=0.0, enable_watchdog=True, watchdog_timeout=0.1)
    c.arm()
    caplog.set_level(logging.INFO, logger=LOGGER)
    fed = c.axis.axis.last_feed
    c.axis.tick(fed + 0.099)
    assert c.axis.axis.state == CLOSED_LOOP_CONTROL and caplog.messages == []
    c.axis.tick(fed + 0.1001)
    c.axis.tick(fed + 0.11)
    assert c.axis.axis.state == IDLE
    assert caplog.messages == ["node 4: disarmed, WATCHDOG_TIMER_EXPIRED"]


# -- the plant under each kind of control ----------------------------------------------------
def test_the_velocity_loop_steps_at_the_controller_period_and_drives_its_torque(clocked):
    c = clocked(heartbeat_ms=0.0, encoder_ms=0.0)
    for name, values in (("Set_Vel_Gains", {"Vel_Gain": 2.0, "Vel_Integrator_Gain": 5.0}),
                         ("Set_Controller_Mode", {"Control_Mode": VELOCITY_CONTROL,
                                                  "Input_Mode": 1}),
                         ("Set_Input_Vel", {"Input_Vel": 0.5, "Input_Torque_FF": 0.0}),
                         ("Set_Axis_State", {"Axis_Requested_State": CLOSED_LOOP_CONTROL})):
        c.send(name, **values)
    c.run_until(0.001)
    assert c.axis.axis.state == CLOSED_LOOP_CONTROL
    calls = []
    control = c.axis.axis.control
    c.axis.axis.control = lambda pos, vel: calls.append(pos) or control(pos, vel)
    c.run_until(c.now + 0.01)
    assert len(calls) == pytest.approx(80, abs=1)  # 8 kHz over 10 ms
    c.run_until(0.3)
    kt = c.axis.cfg.axis.torque_constant
    assert c.axis.velocity() > 0.15 and c.axis.axis.torque > 0.5
    assert c.axis.plant.current == pytest.approx(c.axis.axis.torque / kt, rel=1e-12)
    assert calls[-1] == pytest.approx(c.axis.position(), abs=0.001)


def test_torque_control_is_clamped_near_the_velocity_limit_at_the_measured_speed(clocked):
    c = clocked(heartbeat_ms=0.0, encoder_ms=0.0)
    c.send("Set_Limits", Velocity_Limit=0.05, Current_Limit=40.0)
    c.send("Set_Vel_Gains", Vel_Gain=10.0, Vel_Integrator_Gain=0.0)
    c.arm()
    c.send("Set_Input_Torque", Input_Torque=1.0)
    c.run_until(0.5)
    vel = c.axis.velocity()
    assert 0.02 < vel < 0.05  # the clamp, not the 1 Nm asked for, sets the speed
    kt = c.axis.cfg.axis.torque_constant
    assert c.axis.output_current() == pytest.approx((0.05 - vel) * 10.0 / kt, rel=1e-6)


# -- the serving loop ------------------------------------------------------------------------
class Ticking:
    """A clock that moves by ``step`` each time the loop asks whether to stop."""

    def __init__(self, c, step: float, stop_after: int | None = None) -> None:
        self.c, self.step, self.stop_after, self.asked = c, step, stop_after, 0

    def __call__(self) -> bool:
        self.asked += 1
        if self.stop_after is not None and self.asked > self.stop_after:
            return True
        self.c.now += self.step
        return False


def test_run_handles_every_queued_frame_then_ticks_once_per_pass(clocked):
    c = clocked(start=1.0, heartbeat_ms=1.0, encoder_ms=0.0)
    for v in (1.0, 2.0, 3.0):
        c.send("Set_Limits", Velocity_Limit=v, Current_Limit=40.0)
    stop = Ticking(c, 0.0078125, stop_after=3)
    c.axis.run(stop)
    assert stop.asked == 4
    assert c.axis.counts == {"Set_Limits": 3, "tx_Heartbeat": 3}
    assert c.axis.axis.vel_limit == 3.0
    assert c.axis.axis.last_feed == 1.0078125  # handled at the clock of its pass


def test_run_ends_when_its_duration_is_reached_on_its_own_clock(clocked):
    c = clocked(start=1.0, heartbeat_ms=1.0, encoder_ms=0.0)
    stop = Ticking(c, 0.0078125)
    c.axis.run(stop, duration=3 * 0.0078125)
    assert (stop.asked, c.axis.counts["tx_Heartbeat"]) == (3, 3)


@pytest.mark.parametrize("heartbeat_ms, expect", [
    (1000.0, [0.0, 0.0, 0.005, 0.005]),  # the next heartbeat a second away: a 5 ms poll
    (10.0, [0.0, 0.0, 0.0021875, 0.0]),  # due 2.1875 ms after the second pass, then late
])
def test_run_waits_for_the_bus_no_longer_than_the_next_due_message_nor_5_ms(
        clocked, monkeypatch, heartbeat_ms: float, expect: list[float]):
    c = clocked(heartbeat_ms=heartbeat_ms, encoder_ms=0.0)
    c.send("Set_Limits", Velocity_Limit=3.0, Current_Limit=40.0)
    waits = []
    recv = c.axis.bus.recv

    def timed(timeout: float | None = None) -> can.Message | None:
        waits.append(timeout)
        return recv(timeout=timeout)
    monkeypatch.setattr(c.axis.bus, "recv", timed)
    c.axis.run(Ticking(c, 2**-8, stop_after=3))
    # pass 1: the heartbeat is due (no wait), the queued frame, then the empty queue at once
    assert waits == pytest.approx(expect, abs=1e-12)


def test_run_does_nothing_when_told_to_stop_before_it_starts(clocked):
    c = clocked(heartbeat_ms=1.0)
    c.send("Estop", data=b"")
    c.axis.run(lambda: True)
    assert c.axis.counts == Counter() and c.axis.axis.active_errors == 0
