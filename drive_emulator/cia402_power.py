"""The CiA 402 power state machine (IEC 61800-7-201 figure "state machine"), pure: no I/O.

A controlword moves the machine by the numbered transitions of the standard; a fault takes any
state to Fault reaction active (13), which completes to Fault (14) once the output is off; the
0 -> 1 edge of the fault-reset bit 7 leaves Fault (15). Quick stop active holds the output off
until Disable voltage (12) or Enable operation (16): the quick stop option code of a drive whose
CST quick stop is "torque off and stay".
"""

from __future__ import annotations

from enum import Enum


class PowerState(Enum):
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


S = PowerState

# Statusword bits 0-3, 5, 6 of each state; the names are python-canopen's State402 names.
STATE_BITS = {
    S.NOT_READY_TO_SWITCH_ON: 0x00,
    S.SWITCH_ON_DISABLED: 0x40,
    S.READY_TO_SWITCH_ON: 0x21,
    S.SWITCHED_ON: 0x23,
    S.OPERATION_ENABLED: 0x27,
    S.QUICK_STOP_ACTIVE: 0x07,
    S.FAULT_REACTION_ACTIVE: 0x0F,
    S.FAULT: 0x08,
}
SW_VOLTAGE_ENABLED = 0x0010
SW_REMOTE = 0x0200
SW_INTERNAL_LIMIT = 0x0800  # the target torque was clamped to 0x6072
SW_FOLLOWING = 0x1000  # CSx modes: the drive follows the target value

CW_FAULT_RESET = 0x0080

# States with the power stage on (voltage applied to the motor).
POWERED = frozenset({S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED,
                     S.QUICK_STOP_ACTIVE})


def command(cw: int) -> str | None:
    """The device-control command a controlword encodes (bits 0-3 and 7), or None."""
    if cw & 0x0082 == 0x0000:
        return "disable voltage"
    if cw & 0x0086 == 0x0002:
        return "quick stop"
    if cw & 0x0087 == 0x0006:
        return "shutdown"
    if cw & 0x008F == 0x0007:
        return "switch on"  # also "disable operation" from Operation enabled
    if cw & 0x008F == 0x000F:
        return "enable operation"
    return None


# (state, command) -> (next state, transition number)
_TRANSITIONS: dict[tuple[PowerState, str], tuple[PowerState, int]] = {
    (S.SWITCH_ON_DISABLED, "shutdown"): (S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, "switch on"): (S.SWITCHED_ON, 3),
    (S.READY_TO_SWITCH_ON, "enable operation"): (S.SWITCHED_ON, 3),  # 3 then 4
    (S.SWITCHED_ON, "enable operation"): (S.OPERATION_ENABLED, 4),
    (S.OPERATION_ENABLED, "switch on"): (S.SWITCHED_ON, 5),
    (S.SWITCHED_ON, "shutdown"): (S.READY_TO_SWITCH_ON, 6),
    (S.READY_TO_SWITCH_ON, "disable voltage"): (S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, "quick stop"): (S.SWITCH_ON_DISABLED, 7),
    (S.OPERATION_ENABLED, "shutdown"): (S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, "disable voltage"): (S.SWITCH_ON_DISABLED, 9),
    (S.SWITCHED_ON, "disable voltage"): (S.SWITCH_ON_DISABLED, 10),
    (S.SWITCHED_ON, "quick stop"): (S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, "quick stop"): (S.QUICK_STOP_ACTIVE, 11),
    (S.QUICK_STOP_ACTIVE, "disable voltage"): (S.SWITCH_ON_DISABLED, 12),
    (S.QUICK_STOP_ACTIVE, "enable operation"): (S.OPERATION_ENABLED, 16),
}


class PowerMachine:
    """One drive's power state, fed controlwords and faults."""

    def __init__(self) -> None:
        self.state = S.NOT_READY_TO_SWITCH_ON
        self.last_cw = 0
        self.transitions: list[int] = []  # every transition taken, by number

    def _go(self, state: PowerState, number: int) -> None:
        self.state = state
        self.transitions.append(number)

    def initialised(self) -> None:
        """Self-test done: Not ready to switch on -> Switch on disabled (1)."""
        if self.state is S.NOT_READY_TO_SWITCH_ON:
            self._go(S.SWITCH_ON_DISABLED, 1)

    def controlword(self, cw: int) -> None:
        """Apply a controlword; a command with no transition from this state is ignored."""
        rising_reset = bool(cw & CW_FAULT_RESET) and not self.last_cw & CW_FAULT_RESET
        self.last_cw = cw
        if self.state is S.FAULT:
            if rising_reset:
                self._go(S.SWITCH_ON_DISABLED, 15)
            return
        cmd = command(cw)
        # At most two steps: Ready to switch on with Enable operation takes 3 and then 4.
        for _ in range(2):
            step = _TRANSITIONS.get((self.state, cmd)) if cmd is not None else None
            if step is None:
                return
            self._go(*step)

    def fault(self) -> bool:
        """A fault: any state but the two fault states -> Fault reaction active (13).
        Returns whether this was a new fault."""
        if self.state in (S.FAULT_REACTION_ACTIVE, S.FAULT):
            return False
        self._go(S.FAULT_REACTION_ACTIVE, 13)
        return True

    def reaction_done(self) -> None:
        """The output is off: Fault reaction active -> Fault (14)."""
        if self.state is S.FAULT_REACTION_ACTIVE:
            self._go(S.FAULT, 14)

    @property
    def output_on(self) -> bool:
        """The drive applies the target torque only in Operation enabled."""
        return self.state is S.OPERATION_ENABLED

    def statusword(self, limited: bool = False, following: bool = False) -> int:
        sw = STATE_BITS[self.state] | SW_REMOTE
        if self.state in POWERED:
            sw |= SW_VOLTAGE_ENABLED
        if limited:
            sw |= SW_INTERNAL_LIMIT
        if following and self.state is S.OPERATION_ENABLED:
            sw |= SW_FOLLOWING
        return sw
