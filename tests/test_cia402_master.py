"""The emulated CiA 402 drive under a CANopen master that is not ours: python-canopen's
BaseNode402 and its network's SYNC producer, over an in-process python-can virtual bus.

Boot-up -> PDO set-up read by SDO -> NMT operational -> CST -> Operation enabled; a target
torque through RPDO1 moves the motor, seen through TPDO1/TPDO2; an injected fault (SDO 0x2001)
gives FAULT with its EMCY, and BaseNode402's fault reset brings it back to Operation enabled.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from drive_emulator.cia402 import DEFAULT_EDS, Cia402Config, Cia402Drive
from tests.harness import wait_until

SYNC_S = 0.005


@pytest.fixture
def rig() -> Iterator[tuple[BaseNode402, canopen.Network, Cia402Drive]]:
    channel = f"cia402-master-{uuid.uuid4()}"
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    node = BaseNode402(1, str(DEFAULT_EDS))
    # python-canopen's waits (0.2-0.8 s) stretched: the drive is a thread of this process on a
    # loaded machine. They bound how long a step may take, not what the step must show.
    node.TIMEOUT_CHECK_TPDO = node.TIMEOUT_SWITCH_OP_MODE = 2.0
    node.TIMEOUT_SWITCH_STATE_SINGLE, node.TIMEOUT_SWITCH_STATE_FINAL = 2.0, 10.0
    node.sdo.RESPONSE_TIMEOUT = 2.0
    network.add_node(node)
    # SYNC watch at 0.5 s: python-can's periodic SYNC thread may stall for tens of ms here.
    drive = Cia402Drive(can.Bus(interface="virtual", channel=channel), 1,
                        Cia402Config(sync_timeout_ms=500.0))
    stop = threading.Event()
    thread = threading.Thread(target=drive.run, args=(stop.is_set,), daemon=True)
    thread.start()
    try:
        yield node, network, drive
    finally:
        network.sync.stop()
        for pdo in node.rpdo.values():
            pdo.stop()
        stop.set()
        thread.join(5.0)
        network.disconnect()
        drive.bus.shutdown()


def wait_tpdo(node: BaseNode402, n: int, cycles: int = 3) -> None:
    for _ in range(cycles):
        assert node.tpdo[n].wait_for_reception(1.0) is not None


def test_basenode402_drives_it_to_cst_moves_it_and_resets_a_fault(rig) -> None:
    node, network, drive = rig
    node.nmt.wait_for_heartbeat(2.0)
    assert node.nmt.state == "PRE-OPERATIONAL"
    node.setup_402_state_machine()  # uploads every PDO record of the EDS by SDO
    assert [v.index for v in node.tpdo[1]] == [0x6041, 0x6064]
    assert [v.index for v in node.tpdo[2]] == [0x606C, 0x6077]
    assert [v.index for v in node.rpdo[1]] == [0x6040, 0x6071]
    assert node.sdo[0x1000].raw & 0xFFFF == 402

    network.sync.start(SYNC_S)
    node.rpdo[1].start(SYNC_S)  # a synchronous RPDO: the master sends it every cycle
    node.nmt.state = "OPERATIONAL"
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    assert drive.power.transitions == [1, 2, 3, 4]

    wait_tpdo(node, 1)
    q0 = node.tpdo[1]["Position actual value"].raw
    node.rpdo[1]["Target torque"].raw = 5000  # 5x rated = 1 Nm = 10 A through 0.1 Nm/A
    # 10 A against 1.5 A Coulomb friction and B + k_vis = 17.5 A s/rad: about 0.5 rad/s, so
    # hundreds of counts (16384/rev) in a fraction of a second; the velocity reads positive.
    deadline = time.monotonic() + 10.0
    moved = 0
    while moved <= 200 and time.monotonic() < deadline:
        wait_tpdo(node, 1, cycles=1)
        moved = node.tpdo[1]["Position actual value"].raw - q0
    wait_tpdo(node, 2)
    assert moved > 200
    assert node.tpdo[2]["Velocity actual value"].raw > 0
    assert node.tpdo[2]["Torque actual value"].raw == 5000

    node.rpdo[1]["Target torque"].raw = 0
    node.sdo[0x2001].raw = 0x2310  # inject a drive fault: continuous over-current
    node.check_statusword()
    wait_tpdo(node, 1)
    assert node.state == "FAULT"
    [emcy] = node.emcy.active
    assert emcy.code == 0x2310 and emcy.register == 0x03  # generic + current
    assert node.sdo[0x603F].raw == 0x2310

    node.reset_from_fault()
    assert node.state == "OPERATION ENABLED"
    assert drive.power.transitions == [1, 2, 3, 4, 13, 14, 15, 2, 3, 4]
    assert node.emcy.active == []  # the error-reset EMCY cleared python-canopen's list
    assert node.sdo[0x603F].raw == 0


def test_a_lost_master_heartbeat_is_an_emcy_the_master_sees_reset_on_its_return(rig) -> None:
    """Disabled, the consumer's timeout is EMCY 0x8130 and the communication bit of 0x1001, no
    fault; the master's next heartbeat resets it with EMCY 0x0000, which clears python-canopen's
    active list (as CANopenNode's CO_HBconsumer does)."""
    node, network, drive = rig
    node.nmt.wait_for_heartbeat(2.0)
    # Master 127, 1.5 s: the checks after the reset must come before the next timeout.
    node.sdo[0x1016][1].raw = 127 << 16 | 1500
    network.send_message(0x77F, b"\x05")
    wait_until(lambda: [e.code for e in node.emcy.active] == [0x8130],
               "[e.code for e in node.emcy.active] == [0x8130]")
    assert node.emcy.active[0].register == 0x10 and node.sdo[0x1001].raw == 0x10
    assert drive.power.state.value == "SWITCH ON DISABLED"
    network.send_message(0x77F, b"\x05")
    wait_until(lambda: node.emcy.log[-1].code == 0x0000, "node.emcy.log[-1].code == 0x0000")
    assert node.emcy.active == [] and node.sdo[0x1001].raw == 0
