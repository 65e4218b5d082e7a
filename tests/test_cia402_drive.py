"""The emulated CiA 402 drive frame by frame: NMT, SDO (with aborts), heartbeat, EMCY, PDOs.

The test is the clock (tests.cia402_bench's ``bench``): every frame is handed to the drive at a
chosen time and every frame it sends is read back from the other end of a virtual bus, so
nothing here depends on scheduling.
"""

from __future__ import annotations

import math
import struct

import pytest

from drive_emulator.cia402 import Cia402Config
from drive_emulator.cia402_power import PowerState
from tests.cia402_bench import SYNC, abort_code, emcys, tpdos

# -- NMT and heartbeat ---------------------------------------------------------------------

def test_boot_up_then_heartbeat_at_0x1017(bench) -> None:
    b = bench(Cia402Config(heartbeat_ms=100))
    assert b.frames() == [(0x701, b"\x00")]  # boot-up
    assert b.tick(0.0) == [(0x701, b"\x7f")]  # pre-operational
    assert b.tick(0.099) == []
    assert b.tick(0.001) == [(0x701, b"\x7f")]
    b.write(0x1017, 0, 20, 2)
    assert b.tick(0.019) == []
    assert b.tick(0.001) == [(0x701, b"\x7f")]
    b.write(0x1017, 0, 0, 2)  # 0 = no heartbeat
    assert b.tick(1.0) == []


def test_nmt_states_and_their_services(bench) -> None:
    b = bench()
    b.tick(0.0)
    assert b.send(0x000, bytes([0x01, 2])) == [] and b.drive.nmt == 0x7F  # another node
    b.send(0x000, bytes([0x01, 1]))
    assert b.tick(0.0) == [(0x701, b"\x05")]  # a state change is announced at once
    b.send(0x000, bytes([0x02, 0]))  # broadcast stop
    assert b.tick(0.0) == [(0x701, b"\x04")]
    assert b.send(0x601, struct.pack("<BHBI", 0x40, 0x1000, 0, 0)) == []  # no SDO when stopped
    assert b.send(*SYNC) == []
    b.send(0x000, bytes([0x80, 1]))
    assert b.tick(0.0) == [(0x701, b"\x7f")]
    assert b.read(0x1000) == 0x00020192
    assert b.send(*SYNC) == []  # no PDO in pre-operational


def test_reset_node_restores_the_application_and_reset_communication_only_0x1xxx(bench):
    b = bench()
    b.write(0x6072, 0, 1234, 2)
    b.write(0x1017, 0, 500, 2)
    b.write(0x6040, 0, 0x06, 2)
    assert b.drive.power.state is PowerState.READY_TO_SWITCH_ON
    b.frames()
    assert b.send(0x000, bytes([0x82, 1])) == [(0x701, b"\x00")]
    assert (b.read(0x1017), b.read(0x6072)) == (100, 1234)
    assert b.drive.power.state is PowerState.READY_TO_SWITCH_ON
    assert b.send(0x000, bytes([0x81, 1])) == [(0x701, b"\x00")]
    assert b.read(0x6072) == 20000
    assert b.drive.power.state is PowerState.SWITCH_ON_DISABLED and b.drive.nmt == 0x7F


def test_leaving_operational_while_enabled_disables_voltage(bench) -> None:
    b = bench()
    b.operational_enabled()
    b.send(0x000, bytes([0x80, 1]))
    assert b.drive.power.state is PowerState.SWITCH_ON_DISABLED
    assert b.drive.output_current() == 0.0


# -- SDO -----------------------------------------------------------------------------------

def test_sdo_expedited_upload_and_download_frames(bench) -> None:
    b = bench()
    b.frames()
    assert b.upload(0x1000) == bytes([0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00])
    assert b.upload(0x6502) == bytes([0x43, 0x02, 0x65, 0x00, 0x00, 0x02, 0x00, 0x00])
    assert b.send(0x601, bytes([0x2F, 0x60, 0x60, 0x00, 0x0A, 0, 0, 0])) == \
        [(0x581, bytes([0x60, 0x60, 0x60, 0x00, 0, 0, 0, 0]))]
    assert b.upload(0x6061) == bytes([0x4F, 0x61, 0x60, 0x00, 0x0A, 0, 0, 0])
    assert b.read(0x1018, 1) == 0x00534152 and b.read(0x608F, 1) == 16384


@pytest.mark.parametrize(("frame", "code"), [
    (struct.pack("<BHBI", 0x2F, 0x6060, 0, 4), 0x06090030),  # profile torque: refused mode
    (struct.pack("<BHBI", 0x40, 0x5000, 0, 0), 0x06020000),  # no such object
    (struct.pack("<BHBI", 0x40, 0x1018, 9, 0), 0x06090011),  # no such sub-index
    (struct.pack("<BHBI", 0x2B, 0x6041, 0, 0), 0x06010002),  # statusword is read-only
    (struct.pack("<BHBI", 0x23, 0x6040, 0, 6), 0x06070010),  # 4 bytes into a UNSIGNED16
    (struct.pack("<BHBI", 0x23, 0x1A00, 1, 0x60600010), 0x06040041),  # 16 bits of an INT8
    (struct.pack("<BHBI", 0x23, 0x1A00, 1, 0x10000020), 0x06040041),  # not PDO-mappable
    (struct.pack("<BHBI", 0x2F, 0x1A00, 0, 9), 0x06040042),  # more than 8 entries
    (struct.pack("<BHBI", 0x2F, 0x1800, 2, 252), 0x06090030),  # RTR-only type
    (struct.pack("<BHBI", 0x23, 0x2000, 0, 0), 0x06090032),  # a zero torque constant
])
def test_sdo_aborts(bench, frame: bytes, code: int) -> None:
    b = bench()
    if 0x1A00 <= struct.unpack_from("<H", frame, 1)[0] <= 0x1BFF:
        # A mapping is written only with its PDO invalid and sub 0 at 0 (tested below).
        b.write(0x1800, 1, 0x80000181, 4)
        b.write(0x1A00, 0, 0, 1)
    b.frames()
    [(cob, data)] = b.send(0x601, frame)
    assert cob == 0x581 and data[1:4] == frame[1:4]  # the abort names the object
    assert abort_code(data) == code


def test_a_refused_mode_leaves_the_mode_display(bench) -> None:
    b = bench()
    b.write(0x6060, 0, 10, 1)
    abort_code(b.download(0x6060, 0, 8, 1))  # cyclic synchronous position: not supported
    assert b.read(0x6061) == 10


# -- PDOs ----------------------------------------------------------------------------------

def test_tpdos_sample_at_sync_and_rpdo_applies_at_the_next_sync(bench) -> None:
    b = bench()
    b.write(0x6060, 0, 10, 1)
    b.send(0x000, bytes([0x01, 1]))
    b.frames()
    assert b.send(0x201, struct.pack("<Hh", 0x06, 0)) == []
    assert b.drive.power.state is PowerState.SWITCH_ON_DISABLED  # held until the SYNC
    out = tpdos(b.send(*SYNC, dt=0.001))
    assert out[0x181][0] & 0x4F == 0x40  # sampled before the RPDO was applied
    assert b.drive.power.state is PowerState.READY_TO_SWITCH_ON
    assert tpdos(b.send(*SYNC, dt=0.001))[0x181][0] & 0x6F == 0x21
    for cw in (0x07, 0x0F):
        b.send(0x201, struct.pack("<Hh", cw, 0))
        b.send(*SYNC, dt=0.001)
    assert b.drive.power.state is PowerState.OPERATION_ENABLED
    b.send(0x201, struct.pack("<Hh", 0x0F, 1000))  # 1000/1000 of 0.2 Nm / 0.1 Nm/A = 2 A
    b.tick(0.005)
    assert b.drive.plant.current == 0.0  # not before the SYNC
    b.send(*SYNC, dt=0.001)
    b.tick(0.005)
    assert b.drive.plant.current == pytest.approx(2.0)
    sw, pos = tpdos(b.send(*SYNC, dt=0.001))[0x181]
    vel, torque = tpdos(b.send(*SYNC, dt=0.0))[0x281]
    assert sw & 0x6F == 0x27 and sw & 0x1000  # operation enabled, following the target
    fb = b.drive.plant.feedback()
    assert torque == 1000 and pos == fb.counts
    assert vel == round(fb.velocity * 16384 / (2 * math.pi))  # increments per second


def test_the_torque_is_clamped_to_0x6072_and_flagged(bench) -> None:
    b = bench()
    b.operational_enabled()
    b.write(0x6072, 0, 500, 2)
    b.send(0x201, struct.pack("<Hh", 0x0F, -1500))
    b.send(*SYNC, dt=0.001)
    b.tick(0.001)
    assert b.drive.plant.current == pytest.approx(-1.0)  # -500/1000 of 0.2 Nm at 0.1 Nm/A
    sw, _ = tpdos(b.send(*SYNC, dt=0.001))[0x181]
    assert sw & 0x0800 and b.drive.counts["torque_clamped"] == 1
    b.send(0x201, struct.pack("<Hh", 0x0F, 400))
    b.send(*SYNC, dt=0.001)
    sw, _ = tpdos(b.send(*SYNC, dt=0.001))[0x181]
    assert not sw & 0x0800


def test_event_driven_rpdo_applies_at_once_and_tpdo_every_second_sync(bench) -> None:
    b = bench()
    b.write(0x1400, 2, 255, 1)
    b.write(0x1801, 2, 2, 1)
    b.send(0x000, bytes([0x01, 1]))
    b.frames()
    b.send(0x201, struct.pack("<Hh", 0x06, 0))
    assert b.drive.power.state is PowerState.READY_TO_SWITCH_ON  # no SYNC needed
    sent = [sorted({cob for cob, _ in b.send(*SYNC, dt=0.001)}) for _ in range(4)]
    assert sent == [[0x181], [0x181, 0x281], [0x181], [0x181, 0x281]]


def test_event_driven_tpdo_on_change_with_event_timer_and_inhibit(bench) -> None:
    b = bench()
    b.write(0x1800, 2, 255, 1)
    b.write(0x1800, 5, 50, 2)  # event timer 50 ms
    b.write(0x1800, 3, 100, 2)  # inhibit 10 ms
    b.send(0x000, bytes([0x01, 1]))
    assert [c for c, _ in b.tick(0.001) if c == 0x181] == [0x181]  # first value
    assert [c for c, _ in b.tick(0.001) if c == 0x181] == []  # unchanged
    b.write(0x6040, 0, 0x06, 2)  # statusword changes, but within the inhibit time
    assert [c for c, _ in b.tick(0.001) if c == 0x181] == []
    assert [c for c, _ in b.tick(0.009) if c == 0x181] == [0x181]  # 11 ms after the first
    assert [c for c, _ in b.tick(0.048) if c == 0x181] == []
    assert [c for c, _ in b.tick(0.003) if c == 0x181] == [0x181]  # event timer


def test_a_tpdo_remapped_by_sdo(bench) -> None:
    b = bench()
    b.write(0x1801, 1, 0x80000281, 4)
    b.write(0x1A01, 0, 0, 1)
    b.write(0x1A01, 1, 0x60410010, 4)
    b.write(0x1A01, 2, 0x60610008, 4)
    b.write(0x1A01, 0, 2, 1)
    b.write(0x1801, 1, 0x281, 4)
    b.write(0x6060, 0, 10, 1)
    b.send(0x000, bytes([0x01, 1]))
    b.frames()
    frames = dict(b.send(*SYNC, dt=0.001))
    sw, mode = struct.unpack("<Hb", frames[0x281])
    assert sw & 0x4F == 0x40 and mode == 10


@pytest.mark.parametrize("disabled, sent", [(0x1801, 0x181), (0x1800, 0x281)])
def test_a_disabled_pdo_is_not_sent_and_the_others_are(bench, disabled: int, sent: int):
    b = bench()
    b.write(disabled, 1, 0x80000000 | b.read(disabled, 1), 4)
    b.send(0x000, bytes([0x01, 1]))
    b.frames()
    assert [c for c, _ in b.send(*SYNC, dt=0.001)] == [sent]


# -- EMCY ----------------------------------------------------------------------------------

def test_rpdo_of_the_wrong_length_is_emcy_8210(bench) -> None:
    b = bench()
    b.send(0x000, bytes([0x01, 1]))
    b.frames()
    assert emcys(b.send(0x201, b"\x0f\x00\x00")) == [(0x8210, 0x10)]
    assert b.drive.counts["rpdo_bad_length"] == 1
    assert b.drive._pending_rpdo == {}  # a short one is not processed


def test_a_long_rpdo_is_processed_and_reported_as_emcy_8220(bench) -> None:
    """CANopenNode's behaviour: the mapped bytes are taken, the extra ones reported."""
    b = bench()
    b.operational_enabled()
    assert emcys(b.send(0x201, struct.pack("<Hh", 0x0F, 250) + b"\xee")) == [(0x8220, 0x10)]
    b.send(*SYNC, dt=0.001)
    assert b.drive.target == 250 and b.drive.counts["rpdo_bad_length"] == 1


def test_an_rpdo_received_before_leaving_operational_is_never_applied(bench) -> None:
    b = bench()
    b.operational_enabled()
    b.send(0x201, struct.pack("<Hh", 0x0F, 800))
    b.send(0x000, bytes([0x80, 1]))  # pre-operational before its SYNC
    b.send(0x000, bytes([0x01, 1]))
    b.operational_enabled()
    b.send(*SYNC, dt=0.001)
    assert b.drive.target == 0


def test_the_heartbeat_consumer_sleeps_in_stopped(bench) -> None:
    """CiA 301: no heartbeat monitoring and no EMCY in Stopped; it arms again on the next
    heartbeat once pre-operational."""
    b = bench()
    b.write(0x1016, 1, 5 << 16 | 100, 4)  # master 5, 100 ms
    b.send(0x705, b"\x05", dt=0.001)
    b.send(0x000, bytes([0x02, 1]))  # stopped
    b.send(0x705, b"\x05", dt=0.01)  # ignored while stopped
    assert emcys(b.tick(0.5)) == [] and b.drive.emcy_sent == []
    b.send(0x000, bytes([0x80, 1]))
    b.send(0x705, b"\x05", dt=0.001)
    assert emcys(b.tick(0.05)) == []
    assert emcys(b.tick(0.2)) == [(0x8130, 0x10)]


@pytest.mark.parametrize(("writes", "code"), [
    ([(0x1A00, 0, 0, 1)], 0x06010000),  # the mapping of a valid TPDO
    ([(0x1800, 1, 0x80000181, 4), (0x1A00, 1, 0x60410010, 4)], 0x06010000),  # sub 0 not 0
    ([(0x1800, 1, 0x182, 4)], 0x06090030),  # a valid PDO's COB-ID changed
    ([(0x1800, 1, 0x80000181, 4), (0x1A00, 0, 0, 1), (0x1800, 1, 0x181, 4)],
     0x06090030),  # made valid with nothing mapped
])
def test_pdo_configuration_follows_the_cia301_order(bench, writes, code) -> None:
    """What CANopenNode refuses, refused here too: a master that skips a step fails against
    a real stack, so it must fail against this one (ours did: its sub 0 writes were no-ops)."""
    b = bench()
    *before, (index, sub, value, size) = writes
    for w in before:
        b.write(*w)
    assert abort_code(b.download(index, sub, value, size)) == code


def test_sync_loss_while_enabled_is_fault_and_emcy_8700(bench) -> None:
    b = bench(Cia402Config(sync_timeout_ms=50.0))
    b.operational_enabled()
    assert emcys(b.tick(0.2)) == []  # no SYNC yet: the watch is not armed
    assert b.drive.power.state is PowerState.OPERATION_ENABLED
    b.send(*SYNC)
    assert emcys(b.tick(0.049)) == []
    assert emcys(b.tick(0.002)) == [(0x8700, 0x11)]  # generic + communication
    assert b.drive.power.state is PowerState.FAULT_REACTION_ACTIVE
    b.tick(0.001)
    assert b.drive.power.state is PowerState.FAULT
    assert b.read(0x603F) == 0x8700 and b.read(0x1001) == 0x11


def test_heartbeat_consumer_loss_is_fault_and_emcy_8130_only_while_enabled(bench) -> None:
    b = bench()
    b.write(0x1016, 1, 127 << 16 | 100, 4)
    assert emcys(b.tick(1.0)) == []  # not armed before the master's first heartbeat
    b.send(0x77F, b"\x05")
    assert emcys(b.tick(0.101)) == [(0x8130, 0x10)]  # disabled: reported, no fault
    assert b.drive.power.state is PowerState.SWITCH_ON_DISABLED
    assert (b.read(0x1001), b.read(0x603F)) == (0x10, 0)  # the error bit, not a fault
    b.operational_enabled()
    # The master's heartbeat back: CANopenNode resets the consumer's error with EMCY 0x0000.
    assert emcys(b.send(0x77F, b"\x05")) == [(0x0000, 0x00)]
    assert b.read(0x1001) == 0
    for _ in range(9):
        b.send(*SYNC, dt=0.01)
        b.tick(0.0)
    b.send(*SYNC, dt=0.01)
    assert emcys(b.tick(0.002)) == [(0x8130, 0x11)]
    assert b.drive.power.state is PowerState.FAULT_REACTION_ACTIVE


def test_injected_fault_emcy_and_its_reset(bench) -> None:
    b = bench()
    b.operational_enabled()
    b.write(0x2001, 0, 0x2310, 2)
    assert emcys(b.other) == [(0x2310, 0x03)]  # generic + current
    assert b.drive.power.state is PowerState.FAULT_REACTION_ACTIVE
    b.tick(0.001)
    assert b.drive.power.state is PowerState.FAULT
    assert (b.read(0x603F), b.read(0x1001)) == (0x2310, 0x03)
    b.write(0x6040, 0, 0x00, 2)
    b.other.clear()
    b.write(0x6040, 0, 0x80, 2)
    assert emcys(b.other) == [(0x0000, 0x00)]  # error reset
    assert b.drive.power.state is PowerState.SWITCH_ON_DISABLED
    assert b.read(0x603F) == 0
