"""The CiA 402 power state machine, transition by transition, against a table written here from
the standard (not from the module), and statusword values against python-canopen's State402."""

from __future__ import annotations

import pytest
from canopen.profiles.p402 import State402

from drive_emulator.cia402_power import (
    CW_FAULT_RESET,
    SW_INTERNAL_LIMIT,
    SW_VOLTAGE_ENABLED,
    PowerMachine,
    PowerState,
    command,
)

S = PowerState
CW = {"disable voltage": 0x00, "quick stop": 0x02, "shutdown": 0x06, "switch on": 0x07,
      "enable operation": 0x0F}

# (from, command) -> (to, transitions); absent = the command is ignored in that state.
EXPECTED = {
    (S.SWITCH_ON_DISABLED, "shutdown"): (S.READY_TO_SWITCH_ON, [2]),
    (S.READY_TO_SWITCH_ON, "switch on"): (S.SWITCHED_ON, [3]),
    (S.READY_TO_SWITCH_ON, "enable operation"): (S.OPERATION_ENABLED, [3, 4]),
    (S.READY_TO_SWITCH_ON, "disable voltage"): (S.SWITCH_ON_DISABLED, [7]),
    (S.READY_TO_SWITCH_ON, "quick stop"): (S.SWITCH_ON_DISABLED, [7]),
    (S.SWITCHED_ON, "enable operation"): (S.OPERATION_ENABLED, [4]),
    (S.SWITCHED_ON, "shutdown"): (S.READY_TO_SWITCH_ON, [6]),
    (S.SWITCHED_ON, "disable voltage"): (S.SWITCH_ON_DISABLED, [10]),
    (S.SWITCHED_ON, "quick stop"): (S.SWITCH_ON_DISABLED, [10]),
    (S.OPERATION_ENABLED, "switch on"): (S.SWITCHED_ON, [5]),
    (S.OPERATION_ENABLED, "shutdown"): (S.READY_TO_SWITCH_ON, [8]),
    (S.OPERATION_ENABLED, "disable voltage"): (S.SWITCH_ON_DISABLED, [9]),
    (S.OPERATION_ENABLED, "quick stop"): (S.QUICK_STOP_ACTIVE, [11]),
    (S.QUICK_STOP_ACTIVE, "disable voltage"): (S.SWITCH_ON_DISABLED, [12]),
    (S.QUICK_STOP_ACTIVE, "enable operation"): (S.OPERATION_ENABLED, [16]),
}

PATH = {  # controlwords that reach each state from power-on
    S.SWITCH_ON_DISABLED: [],
    S.READY_TO_SWITCH_ON: [0x06],
    S.SWITCHED_ON: [0x06, 0x07],
    S.OPERATION_ENABLED: [0x06, 0x07, 0x0F],
    S.QUICK_STOP_ACTIVE: [0x06, 0x07, 0x0F, 0x02],
}


def machine_in(state: PowerState) -> PowerMachine:
    m = PowerMachine()
    assert m.state is S.NOT_READY_TO_SWITCH_ON
    m.initialised()
    if state in (S.FAULT_REACTION_ACTIVE, S.FAULT):
        m.fault()
        if state is S.FAULT:
            m.reaction_done()
    for cw in PATH.get(state, []):
        m.controlword(cw)
    assert m.state is state
    m.transitions.clear()
    return m


@pytest.mark.parametrize("state", list(PATH))
@pytest.mark.parametrize("cmd", list(CW))
def test_every_command_in_every_operating_state(state: PowerState, cmd: str) -> None:
    m = machine_in(state)
    m.controlword(CW[cmd])
    to, numbers = EXPECTED.get((state, cmd), (state, []))
    assert (m.state, m.transitions) == (to, numbers)
    assert m.output_on == (to is S.OPERATION_ENABLED)


@pytest.mark.parametrize("state", list(PATH))
def test_a_fault_from_any_operating_state_is_reaction_then_fault(state: PowerState) -> None:
    m = machine_in(state)
    assert m.fault() is True
    assert m.state is S.FAULT_REACTION_ACTIVE and not m.output_on
    assert m.fault() is False  # a second fault while reacting is not a new one
    m.reaction_done()
    assert (m.state, m.transitions) == (S.FAULT, [13, 14])


@pytest.mark.parametrize("state", [S.FAULT_REACTION_ACTIVE, S.FAULT])
@pytest.mark.parametrize("cw", [*CW.values(), 0x0B, 0x0E])
def test_no_command_leaves_the_fault_states(state: PowerState, cw: int) -> None:
    m = machine_in(state)
    m.controlword(cw)
    assert m.state is state and m.transitions == []


def test_fault_reset_is_the_rising_edge_of_bit_7() -> None:
    m = machine_in(S.OPERATION_ENABLED)
    m.controlword(0x0F | CW_FAULT_RESET)  # bit 7 already high when the fault comes
    m.fault()
    m.reaction_done()
    m.controlword(0x0F | CW_FAULT_RESET)  # held high: no edge
    assert m.state is S.FAULT
    m.controlword(0x00)
    m.controlword(CW_FAULT_RESET)  # 0 -> 1
    assert m.state is S.SWITCH_ON_DISABLED and m.transitions[-1] == 15
    m.controlword(CW_FAULT_RESET | 0x06)  # bit 7 set: no shutdown command
    assert m.state is S.SWITCH_ON_DISABLED


def test_command_decoding_uses_the_standard_masks() -> None:
    assert command(0x0F) == "enable operation" and command(0x1F) == "enable operation"
    assert command(0x07) == "switch on" and command(0x06) == "shutdown"
    assert command(0x02) == "quick stop" and command(0x0B) == "quick stop"
    assert command(0x00) == "disable voltage" and command(0x0D) == "disable voltage"
    assert command(0x86) is None and command(0x0E) == "shutdown"


@pytest.mark.parametrize("state", list(S))
def test_statusword_is_what_python_canopen_reads(state: PowerState) -> None:
    m = PowerMachine()
    m.state = state
    mask, value = State402.SW_MASK[state.value]
    sw = m.statusword()
    assert sw & mask == value
    matches = [name for name, (mk, v) in State402.SW_MASK.items() if sw & mk == v]
    assert matches == [state.value]
    assert bool(sw & SW_VOLTAGE_ENABLED) == (state in (
        S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE))
    assert bool(m.statusword(limited=True) & SW_INTERNAL_LIMIT)


# The whole statusword of each state: bits 0-3, 5, 6 of the standard's table, remote (bit 9)
# always, voltage enabled (bit 4) with the power stage on.
STATUSWORD = {
    S.NOT_READY_TO_SWITCH_ON: 0x0200, S.SWITCH_ON_DISABLED: 0x0240,
    S.READY_TO_SWITCH_ON: 0x0231, S.SWITCHED_ON: 0x0233, S.OPERATION_ENABLED: 0x0237,
    S.QUICK_STOP_ACTIVE: 0x0217, S.FAULT_REACTION_ACTIVE: 0x020F, S.FAULT: 0x0208,
}


@pytest.mark.parametrize("state", list(S))
def test_the_statusword_is_the_states_bits_with_limit_and_following_added_alone(
        state: PowerState) -> None:
    """Bit 11 (internal limit) where asked; bit 12 (following the target) only in Operation
    enabled, where the drive applies it; neither by default, and neither takes the others."""
    m = PowerMachine()
    m.state = state
    following = 0x1000 if state is S.OPERATION_ENABLED else 0
    assert (m.statusword(), m.statusword(limited=True), m.statusword(following=True),
            m.statusword(limited=True, following=True)) == (
        STATUSWORD[state], STATUSWORD[state] | 0x0800, STATUSWORD[state] | following,
        STATUSWORD[state] | 0x0800 | following)


def test_the_self_test_is_transition_1_and_happens_once() -> None:
    m = PowerMachine()
    m.initialised()
    m.initialised()
    assert (m.state, m.transitions) == (S.SWITCH_ON_DISABLED, [1])


def test_a_fault_before_any_controlword_is_reset_by_the_first_with_bit_7() -> None:
    m = PowerMachine()
    m.initialised()
    m.fault()
    m.reaction_done()
    m.controlword(CW_FAULT_RESET)  # power-on is bit 7 low: the first one high is an edge
    assert (m.state, m.transitions) == (S.SWITCH_ON_DISABLED, [1, 13, 14, 15])
