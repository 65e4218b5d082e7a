"""The emulated ODrive's axis logic, without a bus: states, refusals, errors, limits."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from drive_emulator.odrive_state import (
    BUSY,
    CANCELLED,
    CLOSED_LOOP_CONTROL,
    DISARMED,
    DRV_FAULT,
    ESTOP_REQUESTED,
    IDLE,
    INVALID_STATE,
    PASSTHROUGH,
    TORQUE_CONTROL,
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


def test_boots_idle_in_position_control_and_refuses_to_arm_there():
    a = ODriveState(P)
    a.request_state(CLOSED_LOOP_CONTROL)
    assert (a.state, a.procedure_result, a.refusals) == (IDLE, INVALID_STATE, 1)
    a.set_input_torque(1.0)
    assert a.torque_setpoint(0.0) == 0.0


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
