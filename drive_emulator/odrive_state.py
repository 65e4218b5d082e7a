"""An ODrive axis as a state machine, without I/O: what it accepts, what it refuses, and the
torque it asks of the motor. Time is passed in; ``drive_emulator.odrive`` puts it on a bus.

Behaviour follows our reading of ODrive firmware 0.6 (docs/can-protocol.rst, the Axis and
Controller reference, and ``can_simple.cpp``):

- Only IDLE and CLOSED_LOOP_CONTROL are emulated; the motor is taken as calibrated. A request
  for any other state is refused: the axis drops to IDLE with procedure result INVALID_STATE.
  UNDEFINED is "no request", as in the firmware, and changes nothing.
- Arming (CLOSED_LOOP_CONTROL) with an error active is refused: the axis stays IDLE with
  procedure result DISARMED and its disarm reason kept. Arming in a control or input mode other
  than TORQUE_CONTROL + PASSTHROUGH is refused with INVALID_STATE: those modes are not emulated.
- An error while armed (watchdog, Estop, an injected one) disarms the axis to IDLE, sets the
  bits in active_errors and disarm_reason, and the procedure result to DISARMED. Clear_Errors
  clears both. The heartbeat's Axis_Error is active_errors | disarm_reason.
- The watchdog (off by default) is fed by every message addressed to the axis; it only disarms
  an armed axis (an idle one has nothing to stop).
- In torque control the torque is clamped to keep the velocity within vel_limit (when
  enable_torque_mode_vel_limit is on, the default):
  (-vel_limit - vel) * vel_gain <= torque <= (vel_limit - vel) * vel_gain,
  then the current (torque / torque_constant) to the current limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sarcd.schema import option

# ODrive.Axis.AxisState, ODrive.Controller.ControlMode/InputMode, ODrive.ProcedureResult
UNDEFINED, IDLE, CLOSED_LOOP_CONTROL = 0, 1, 8
TORQUE_CONTROL, POSITION_CONTROL, PASSTHROUGH = 1, 3, 1
SUCCESS, BUSY, CANCELLED, DISARMED, INVALID_STATE = 0, 1, 2, 3, 13
# ODrive.Error bits
DRV_FAULT = 0x20
WATCHDOG_TIMER_EXPIRED = 0x0100_0000
ESTOP_REQUESTED = 0x0200_0000


@dataclass(frozen=True)
class ODriveParams:
    """The axis configuration a real ODrive keeps in its config tree."""

    torque_constant: float = option(0.04, unit="Nm/A", gt=0.0,
                                    doc="motor.config.torque_constant: torque per amp of Iq")
    current_limit: float = option(40.0, unit="A", gt=0.0,
                                  doc="motor.config.current_lim at boot (Set_Limits changes it)")
    vel_limit: float = option(10.0, unit="rev/s", gt=0.0,
                              doc="controller.config.vel_limit at boot (Set_Limits changes it)")
    vel_gain: float = option(1.0 / 6.0, unit="Nm/(rev/s)", gt=0.0,
                             doc="controller.config.vel_gain: the slope of the torque-mode "
                                 "velocity limit")
    enable_torque_mode_vel_limit: bool = option(
        True, doc="controller.config.enable_torque_mode_vel_limit: clamp torque near vel_limit")
    enable_watchdog: bool = option(False, doc="axis.config.enable_watchdog (off, as shipped)")
    watchdog_timeout: float = option(0.1, unit="s", gt=0.0, le=60.0,
                                     doc="axis.config.watchdog_timeout: no message to the axis "
                                         "for this long while armed disarms it")


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class ODriveState:
    """One axis: state, modes, errors, watchdog and the torque set-point."""

    def __init__(self, p: ODriveParams, now: float = 0.0) -> None:
        self.p = p
        self.state = IDLE
        self.control_mode = POSITION_CONTROL  # the firmware's default: a host must set it
        self.input_mode = PASSTHROUGH
        self.procedure_result = SUCCESS
        self.active_errors = 0
        self.disarm_reason = 0
        self.input_torque = 0.0
        self.vel_limit = p.vel_limit
        self.current_limit = p.current_limit
        self.last_feed = now
        self.refusals = 0  # state requests refused, for the emulator's report

    @property
    def armed(self) -> bool:
        return self.state == CLOSED_LOOP_CONTROL

    @property
    def axis_error(self) -> int:
        return self.active_errors | self.disarm_reason

    # -- messages ---------------------------------------------------------------------------
    def feed(self, now: float) -> None:
        self.last_feed = now

    def request_state(self, requested: int) -> None:
        if requested == UNDEFINED:
            return
        if requested == IDLE:
            if self.armed:
                self.procedure_result = CANCELLED
            self.state = IDLE
            return
        if requested != CLOSED_LOOP_CONTROL:
            self._refuse(INVALID_STATE)
            return
        if self.armed:
            return
        if self.axis_error:
            self._refuse(DISARMED)
        elif (self.control_mode, self.input_mode) != (TORQUE_CONTROL, PASSTHROUGH):
            self._refuse(INVALID_STATE)
        else:
            self.state, self.procedure_result = CLOSED_LOOP_CONTROL, BUSY

    def _refuse(self, result: int) -> None:
        self.state, self.procedure_result = IDLE, result
        self.refusals += 1

    def set_controller_mode(self, control_mode: int, input_mode: int) -> None:
        self.control_mode, self.input_mode = control_mode, input_mode

    def set_input_torque(self, torque: float) -> None:
        self.input_torque = torque if math.isfinite(torque) else 0.0  # NaN would pass clamps

    def set_limits(self, vel_limit: float, current_limit: float) -> None:
        # A NaN limit would disable the clamps (every comparison with it is false): kept out.
        if math.isfinite(vel_limit):
            self.vel_limit = abs(vel_limit)
        if math.isfinite(current_limit):
            self.current_limit = abs(current_limit)

    def estop(self) -> None:
        self.fail(ESTOP_REQUESTED)

    def clear_errors(self) -> None:
        self.active_errors = self.disarm_reason = 0

    def fail(self, bits: int) -> None:
        """An error: set it, and disarm if armed."""
        self.active_errors |= bits
        if self.armed:
            self.state, self.procedure_result = IDLE, DISARMED
            self.disarm_reason |= bits

    # -- time -------------------------------------------------------------------------------
    def check(self, now: float) -> None:
        """The watchdog, at the drive's tick."""
        if self.armed and self.p.enable_watchdog and \
                now - self.last_feed > self.p.watchdog_timeout:
            self.fail(WATCHDOG_TIMER_EXPIRED)

    def torque_setpoint(self, vel: float) -> float:
        """The torque the controller asks for (Nm) at velocity ``vel`` (rev/s), limits applied;
        zero unless armed."""
        if not self.armed:
            return 0.0
        t = self.input_torque
        if self.p.enable_torque_mode_vel_limit:
            g = self.p.vel_gain
            t = _clamp(t, (-self.vel_limit - vel) * g, (self.vel_limit - vel) * g)
        kt = self.p.torque_constant
        return _clamp(t, -self.current_limit * kt, self.current_limit * kt)

    def iq_setpoint(self, vel: float) -> float:
        """The q-axis current for the motor (A)."""
        return self.torque_setpoint(vel) / self.p.torque_constant
