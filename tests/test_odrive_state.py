"""The emulated ODrive's axis logic, without a bus: states, refusals, errors, limits."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from drive_emulator.odrive_state import (
    BUSY,
    CANCELLED,
    CLOSED_LOOP_CONTROL,
    CONTROLLER_PERIOD,
    DISARMED,
    DRV_FAULT,
    ESTOP_REQUESTED,
    IDLE,
    INVALID_STATE,
    PASSTHROUGH,
    POSITION_CONTROL,
    TORQUE_CONTROL,
    VELOCITY_CONTROL,
    WATCHDOG_TIMER_EXPIRED,
    ODriveParams,
    ODriveState,
)

P = ODriveParams()


def armed(p: ODriveParams = P, now: float = 0.0) -> ODriveState:
    a = ODriveState(p, now)
    a.set_controller_mode(TORQUE_CONTROL, PASSTHROUGH)
    a.request_state(CLOSED_LOOP_CONTROL)
    assert (a.state, a.procedure_result) == (CLOSED_LOOP_CONTROL, BUSY)
    return a


def test_boots_idle_in_position_control_and_arms_there_holding_its_position():
    a = ODriveState(P)
    a.set_input_torque(1.0)
    assert a.torque_setpoint(0.0) == 0.0  # idle: no torque
    assert a.control_mode == POSITION_CONTROL  # the firmware's default
    a.request_state(CLOSED_LOOP_CONTROL, pos=1.25)
    assert (a.state, a.procedure_result, a.refusals) == (CLOSED_LOOP_CONTROL, BUSY, 0)
    assert a.input_pos == 1.25 and a.vel_integrator == 0.0
    # At the set-point and at rest, only the torque feed-forward (the input_torque) is asked.
    assert a.control(1.25, 0.0) == 1.0


@pytest.mark.parametrize(("control", "input_mode"), [(0, PASSTHROUGH), (4, PASSTHROUGH),
                                                     (POSITION_CONTROL, 2), (POSITION_CONTROL, 3),
                                                     (POSITION_CONTROL, 5), (VELOCITY_CONTROL, 2),
                                                     (TORQUE_CONTROL, 6), (POSITION_CONTROL, 0)])
def test_modes_not_emulated_are_refused_at_arming(control, input_mode):
    a = ODriveState(P)
    a.set_controller_mode(control, input_mode)
    a.request_state(CLOSED_LOOP_CONTROL)
    assert (a.state, a.procedure_result, a.refusals) == (IDLE, INVALID_STATE, 1)


def in_mode(mode: int, pos: float = 0.0, p: ODriveParams = P) -> ODriveState:
    a = ODriveState(p)
    a.set_controller_mode(mode, PASSTHROUGH)
    a.request_state(CLOSED_LOOP_CONTROL, pos)
    assert a.closes_velocity_loop
    return a


def test_position_control_is_the_firmware_s_cascade():
    a = in_mode(POSITION_CONTROL)
    a.set_input_pos(0.1, 0.5, 0.02)
    # vel_des = 0.5 + 20 x (0.1 - 0.04) = 1.7 rev/s; torque = 0.02 + (1/6)(1.7 - 0.3) + 0.
    t = a.control(0.04, 0.3)
    assert t == pytest.approx(0.02 + (1.7 - 0.3) / 6.0)
    # The integrator took (1/3) x dt x 1.4 after the output (it acts from the next period).
    assert a.vel_integrator == pytest.approx(1.4 / 3.0 * CONTROLLER_PERIOD)
    assert a.torque_setpoint(0.3) == t and a.iq_setpoint(0.3) == pytest.approx(t / 0.04)
    t2 = a.control(0.04, 0.3)
    assert t2 == pytest.approx(t + 1.4 / 3.0 * CONTROLLER_PERIOD)


def test_the_velocity_set_point_is_clamped_to_vel_limit():
    a = in_mode(POSITION_CONTROL)
    a.set_limits(10.0, 100.0)  # 4 Nm of current: the torque is not what limits here
    a.set_input_pos(10.0, 0.0, 0.0)  # 200 rev/s asked; vel_limit is 10
    assert a.control(0.0, 0.0) == pytest.approx(10.0 / 6.0)
    b = in_mode(POSITION_CONTROL, p=replace(P, enable_vel_limit=False))
    b.set_input_pos(0.1, 0.0, 0.0)
    assert b.control(0.0, 0.0) == pytest.approx(2.0 / 6.0)


def test_velocity_control_ignores_the_position():
    a = in_mode(VELOCITY_CONTROL, pos=3.0)
    a.set_input_vel(2.0, -0.1)
    assert a.control(-5.0, 1.0) == pytest.approx(-0.1 + 1.0 / 6.0)


def test_at_the_torque_limit_the_integrator_decays_instead_of_winding_up():
    a = in_mode(VELOCITY_CONTROL)
    a.set_limits(100.0, 2.0)  # 2 A x 0.04 Nm/A = 0.08 Nm
    a.set_input_vel(5.0, 0.0)
    a.vel_integrator = 0.05
    assert a.control(0.0, 0.0) == pytest.approx(0.08)  # 5/6 Nm asked
    assert a.vel_integrator == pytest.approx(0.05 * 0.99)


def test_gains_and_inputs_from_the_bus_keep_out_non_finite_values():
    a = in_mode(POSITION_CONTROL, pos=0.5)
    a.set_input_pos(math.nan, math.inf, math.nan)
    assert (a.input_pos, a.input_vel, a.input_torque) == (0.5, 0.0, 0.0)
    a.set_pos_gain(math.nan)
    a.set_vel_gains(math.inf, 1.0)
    assert (a.pos_gain, a.vel_gain, a.vel_integrator_gain) == (20.0, 1.0 / 6.0, 1.0 / 3.0)
    a.set_pos_gain(5.0)
    a.set_vel_gains(0.5, 2.0)
    assert (a.pos_gain, a.vel_gain, a.vel_integrator_gain) == (5.0, 0.5, 2.0)
    a.set_input_vel(math.nan, 0.25)
    assert (a.input_vel, a.input_torque) == (0.0, 0.25)


def test_arming_again_resets_the_loop_and_idle_asks_no_torque():
    a = in_mode(POSITION_CONTROL)
    a.set_input_pos(0.01, 0.0, 0.0)
    a.control(0.0, 0.0)
    assert a.vel_integrator > 0.0
    a.request_state(IDLE)
    assert a.torque_setpoint(0.0) == 0.0 and not a.closes_velocity_loop
    a.request_state(CLOSED_LOOP_CONTROL, pos=0.7)
    assert (a.input_pos, a.vel_integrator, a.torque) == (0.7, 0.0, 0.0)


@pytest.mark.parametrize("requested", [2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14])
def test_states_not_emulated_are_refused_and_disarm(requested):
    a = armed()
    a.request_state(requested)
    assert (a.state, a.procedure_result) == (IDLE, INVALID_STATE)


def test_undefined_is_no_request():
    a = armed()
    a.request_state(0)
    assert a.state == CLOSED_LOOP_CONTROL


def test_idle_request_cancels_closed_loop():
    a = armed()
    a.request_state(IDLE)
    assert (a.state, a.procedure_result) == (IDLE, CANCELLED)


def test_an_error_disarms_and_blocks_arming_until_cleared():
    a = armed()
    a.fail(DRV_FAULT)
    assert (a.state, a.procedure_result) == (IDLE, DISARMED)
    assert a.axis_error == DRV_FAULT and a.disarm_reason == DRV_FAULT
    a.request_state(CLOSED_LOOP_CONTROL)
    assert (a.state, a.procedure_result) == (IDLE, DISARMED)
    a.clear_errors()
    assert a.axis_error == 0
    a.request_state(CLOSED_LOOP_CONTROL)
    assert a.state == CLOSED_LOOP_CONTROL


def test_estop_disarms_with_its_bit():
    a = armed()
    a.estop()
    assert a.state == IDLE and a.disarm_reason == ESTOP_REQUESTED


def test_watchdog_is_off_by_default_and_when_on_expires_only_unfed_and_armed():
    a = armed(now=0.0)
    a.check(100.0)
    assert a.state == CLOSED_LOOP_CONTROL
    p = replace(P, enable_watchdog=True, watchdog_timeout=0.1)
    a = armed(p, now=0.0)
    a.feed(0.05)
    a.check(0.14)
    assert a.state == CLOSED_LOOP_CONTROL
    a.check(0.16)
    assert a.state == IDLE and a.disarm_reason == WATCHDOG_TIMER_EXPIRED
    idle = ODriveState(p, 0.0)
    idle.check(10.0)
    assert idle.axis_error == 0


def test_torque_passes_through_within_limits():
    a = armed()
    a.set_input_torque(0.3)
    assert a.torque_setpoint(0.0) == 0.3
    assert a.iq_setpoint(0.0) == pytest.approx(0.3 / P.torque_constant)


def test_a_non_finite_torque_is_zero():
    a = armed()
    a.set_input_torque(math.nan)
    assert a.torque_setpoint(0.0) == 0.0


def test_current_limit_clamps_torque_and_set_limits_changes_it():
    a = armed()
    a.set_input_torque(-100.0)
    assert a.torque_setpoint(0.0) == pytest.approx(-P.current_limit * P.torque_constant)
    a.set_limits(10.0, 5.0)
    assert a.iq_setpoint(0.0) == pytest.approx(-5.0)
    a.set_limits(math.nan, math.inf)  # ignored: a NaN would open the clamps
    assert a.iq_setpoint(0.0) == pytest.approx(-5.0) and a.vel_limit == 10.0


def test_torque_mode_velocity_limit_ramps_torque_to_zero_at_vel_limit():
    a = armed()
    a.set_limits(2.0, 40.0)
    a.set_input_torque(1.0)
    g = P.vel_gain
    assert a.torque_setpoint(1.9) == pytest.approx(0.1 * g)
    assert a.torque_setpoint(2.0) == pytest.approx(0.0)
    assert a.torque_setpoint(2.5) == pytest.approx(-0.5 * g)  # beyond it: braking
    a.set_input_torque(-1.0)
    # The band is (-vel_limit - vel, vel_limit - vel) x vel_gain, so braking is limited too.
    assert a.torque_setpoint(1.9) == pytest.approx(-3.9 * g)
    a.set_input_torque(-0.5)
    assert a.torque_setpoint(1.9) == -0.5
    off = armed(replace(P, enable_torque_mode_vel_limit=False))
    off.set_limits(2.0, 40.0)
    off.set_input_torque(1.0)
    assert off.torque_setpoint(2.5) == 1.0


def test_the_loop_saturates_both_ways_and_its_integrator_accumulates():
    a = in_mode(VELOCITY_CONTROL)
    a.set_input_vel(-9.0, 0.0)  # 1.5 Nm asked the other way; the limit is 40 A x 0.04 = 1.6
    a.set_limits(10.0, 5.0)  # now 0.2 Nm
    assert a.control(0.0, 0.0) == pytest.approx(-0.2)
    assert a.torque_setpoint(0.0) == pytest.approx(-0.2)  # the loop's output, not input_torque
    b = in_mode(VELOCITY_CONTROL)
    b.set_input_vel(0.3, 0.0)
    for n in (1, 2, 3):
        b.control(0.0, 0.0)
        assert b.vel_integrator == pytest.approx(n * 0.3 / 3.0 * CONTROLLER_PERIOD)


def test_a_fresh_axis_armed_before_any_set_point_asks_no_torque():
    a = armed()  # torque control, no Set_Input_Torque yet
    assert a.torque_setpoint(0.0) == 0.0
    p = in_mode(POSITION_CONTROL, pos=0.0)
    assert p.control(0.0, 0.0) == 0.0 and p.vel_integrator == 0.0


def test_errors_and_refusals_accumulate():
    a = armed()
    a.fail(DRV_FAULT)
    a.fail(ESTOP_REQUESTED)
    assert a.active_errors == DRV_FAULT | ESTOP_REQUESTED
    assert a.disarm_reason == DRV_FAULT  # the second came after the disarm
    a.request_state(CLOSED_LOOP_CONTROL)
    a.request_state(CLOSED_LOOP_CONTROL)
    assert a.refusals == 2 and a.procedure_result == DISARMED


def test_a_mode_change_while_armed_holds_where_the_axis_is_and_torque_mode_zeroes_the_loop():
    a = in_mode(VELOCITY_CONTROL, pos=0.0)
    a.set_input_vel(0.3, 0.0)
    a.control(0.0, 0.0)
    assert a.vel_integrator > 0.0
    a.set_controller_mode(TORQUE_CONTROL, PASSTHROUGH, pos=2.0)
    a.torque_setpoint(0.0)
    assert a.vel_integrator == 0.0  # zeroed in torque control, as the firmware does
    a.set_controller_mode(POSITION_CONTROL, PASSTHROUGH, pos=2.0)
    assert a.input_pos == 2.0  # not 0.0, where it armed
    a.set_input_vel(0.0, 0.0)
    assert a.control(2.0, 0.0) == 0.0
    idle = ODriveState(P)
    idle.set_controller_mode(POSITION_CONTROL, PASSTHROUGH, pos=5.0)
    assert idle.input_pos == 0.0  # only an armed axis takes it
