"""An ODrive axis as a state machine, without I/O: what it accepts, what it refuses, and the
torque it asks of the motor. Time is passed in; ``drive_emulator.odrive`` puts it on a bus.

Behaviour follows our reading of ODrive firmware 0.6 (docs/can-protocol.rst, the Axis and
Controller reference, and ``can_simple.cpp``):

- Only IDLE and CLOSED_LOOP_CONTROL are emulated; the motor is taken as calibrated. A request
  for any other state is refused: the axis drops to IDLE with procedure result INVALID_STATE.
  UNDEFINED is "no request", as in the firmware, and changes nothing.
- Arming (CLOSED_LOOP_CONTROL) with an error active is refused: the axis stays IDLE with
  procedure result DISARMED and its disarm reason kept. TORQUE_CONTROL, VELOCITY_CONTROL and
  POSITION_CONTROL are emulated with the PASSTHROUGH input mode; arming in another input mode
  (the ramps, the filter, the trapezoidal trajectory, mirroring) or control mode is refused with
  INVALID_STATE. Arming sets the position set-point to the position: the axis holds where it is;
  so does a mode change while armed (the firmware's ``control_mode_updated``).
- The cascade of ``Controller::update`` (controller.cpp): velocity set-point = input_vel +
  pos_gain (input_pos - pos) in POSITION_CONTROL, clamped to vel_limit (enable_vel_limit); torque =
  input_torque + vel_gain (set-point - vel) + the velocity integrator in VELOCITY_CONTROL and
  above. The integrator takes vel_integrator_gain x dt x the velocity error each controller
  period (8 kHz), and decays by 0.99 instead while the torque is at its limit; in
  TORQUE_CONTROL it is zero.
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
TORQUE_CONTROL, VELOCITY_CONTROL, POSITION_CONTROL, PASSTHROUGH = 1, 2, 3, 1
CONTROLLER_PERIOD = 1.0 / 8000.0  # s: the firmware's current_meas_period, its controller's dt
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
                             doc="controller.config.vel_gain at boot: the velocity loop's gain "
                                 "and the slope of the torque-mode velocity limit "
                                 "(Set_Vel_Gains changes it)")
    pos_gain: float = option(20.0, unit="(rev/s)/rev", ge=0.0,
                             doc="controller.config.pos_gain at boot (Set_Pos_Gain changes it)")
    vel_integrator_gain: float = option(1.0 / 3.0, unit="Nm/rev", ge=0.0,
                                        doc="controller.config.vel_integrator_gain at boot, Nm "
                                            "per (rev/s) per s (Set_Vel_Gains changes it)")
    enable_vel_limit: bool = option(True, doc="controller.config.enable_vel_limit: clamp the "
                                              "velocity set-point to vel_limit")
    enable_torque_mode_vel_limit: bool = option(
        True, doc="controller.config.enable_torque_mode_vel_limit: clamp torque near vel_limit")
    enable_watchdog: bool = option(False, doc="axis.config.enable_watchdog (off, as shipped)")
    watchdog_timeout: float = option(0.1, unit="s", gt=0.0, le=60.0,
                                     doc="axis.config.watchdog_timeout: no message to the axis "
                                         "for this long while armed disarms it")


def _finite(x: float) -> float:
    return x if math.isfinite(x) else 0.0  # a NaN would pass every clamp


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
        self.input_pos = 0.0  # rev
        self.input_vel = 0.0  # rev/s
        self.vel_integrator = 0.0  # Nm
        self.torque = 0.0  # Nm: the velocity loop's last output
        self.pos_gain, self.vel_gain = p.pos_gain, p.vel_gain
        self.vel_integrator_gain = p.vel_integrator_gain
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

    @property
    def torque_limit(self) -> float:
        """Nm: the current limit (Set_Limits changes it) through the torque constant."""
        return self.current_limit * self.p.torque_constant

    @property
    def closes_velocity_loop(self) -> bool:
        """Armed in VELOCITY_CONTROL or POSITION_CONTROL: a controller with state, stepped at
        its own period."""
        return self.armed and self.control_mode >= VELOCITY_CONTROL

    def request_state(self, requested: int, pos: float = 0.0) -> None:
        """``pos``: the position estimate (rev), where an axis armed in position control
        holds."""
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
        elif self.control_mode not in (TORQUE_CONTROL, VELOCITY_CONTROL, POSITION_CONTROL) or \
                self.input_mode != PASSTHROUGH:
            self._refuse(INVALID_STATE)
        else:
            self.state, self.procedure_result = CLOSED_LOOP_CONTROL, BUSY
            self.input_pos, self.vel_integrator, self.torque = pos, 0.0, 0.0

    def _refuse(self, result: int) -> None:
        self.state, self.procedure_result = IDLE, result
        self.refusals += 1

    def set_controller_mode(self, control_mode: int, input_mode: int, pos: float = 0.0) -> None:
        """``pos``: the position estimate (rev). Changed while armed, the position set-point is
        taken from it (the firmware's ``control_mode_updated``): no jump back to where the
        axis armed."""
        self.control_mode, self.input_mode = control_mode, input_mode
        if self.armed:
            self.input_pos = pos

    def set_input_torque(self, torque: float) -> None:
        self.input_torque = _finite(torque)

    def set_input_pos(self, pos: float, vel_ff: float, torque_ff: float) -> None:
        # A NaN position would make every later set-point NaN: the firmware takes it, an
        # emulator that cannot be trusted with it holds the last one.
        if math.isfinite(pos):
            self.input_pos = pos
        self.input_vel, self.input_torque = _finite(vel_ff), _finite(torque_ff)

    def set_input_vel(self, vel: float, torque_ff: float) -> None:
        self.input_vel, self.input_torque = _finite(vel), _finite(torque_ff)

    def set_pos_gain(self, gain: float) -> None:
        if math.isfinite(gain):
            self.pos_gain = gain

    def set_vel_gains(self, gain: float, integrator_gain: float) -> None:
        if math.isfinite(gain) and math.isfinite(integrator_gain):
            self.vel_gain, self.vel_integrator_gain = gain, integrator_gain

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
        """The torque the controller asks for (Nm) at velocity ``vel`` (rev/s), limits
        applied; zero unless armed. In VELOCITY_CONTROL and above, the velocity loop's last
        output (``control``)."""
        if not self.armed:
            return 0.0
        if self.control_mode >= VELOCITY_CONTROL:
            return self.torque
        self.vel_integrator = 0.0  # as the firmware's update does in torque control
        t = self.input_torque
        if self.p.enable_torque_mode_vel_limit:
            g = self.vel_gain
            t = _clamp(t, (-self.vel_limit - vel) * g, (self.vel_limit - vel) * g)
        return _clamp(t, -self.torque_limit, self.torque_limit)

    def control(self, pos: float, vel: float, dt: float = CONTROLLER_PERIOD) -> float:
        """One controller period in VELOCITY_CONTROL or POSITION_CONTROL at position ``pos``
        (rev) and velocity ``vel``: the torque (Nm), the integrator advanced."""
        vel_des = self.input_vel
        if self.control_mode >= POSITION_CONTROL:
            vel_des += self.pos_gain * (self.input_pos - pos)
        if self.p.enable_vel_limit:
            vel_des = _clamp(vel_des, -self.vel_limit, self.vel_limit)
        v_err = vel_des - vel
        t = self.input_torque + self.vel_gain * v_err + self.vel_integrator
        limit = self.torque_limit
        if abs(t) > limit:
            t = _clamp(t, -limit, limit)
            self.vel_integrator *= 0.99  # the firmware's anti-windup
        else:
            self.vel_integrator += self.vel_integrator_gain * dt * v_err
        self.torque = t
        return t

    def iq_setpoint(self, vel: float) -> float:
        """The q-axis current for the motor (A)."""
        return self.torque_setpoint(vel) / self.p.torque_constant
