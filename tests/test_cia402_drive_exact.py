"""The emulated CiA 402 drive read back exactly, on the test's clock (``bench``): every counter
past one, the node range and the SI-unit objects, what a reset restores, the fault register
bits, the timers at and one step past their limits, the PDO configuration rules at the first
PDO's index, PDOs that map other objects, and the serving loop. What python-canopen's master
and sarcd's link see of the drive rests on these."""

from __future__ import annotations

import logging
import math
import struct
import uuid
from collections import Counter

import can
import pytest

from drive_emulator.cia402 import (
    EMCY_HEARTBEAT,
    EMCY_SYNC,
    Cia402Config,
    Cia402Drive,
    serve,
)
from drive_emulator.cia402_power import PowerState
from sarcd.plant.encoder import EncoderParams
from sarcd.plant.plant import Feedback, PlantParams
from tests.cia402_bench import SYNC, abort_code, emcys, tpdos
from tests.harness import refuse_sends

ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_TOO_LOW = 0x06090032
ABORT_PDO_LENGTH = 0x06040042
POINT_ONE_DEGREE = 0xFF410000  # 0x60A8: 0.1 degree (CiA 402 SI unit)
MILLI_RPM = 0xFDB44700  # 0x60A9: 0.001 rpm


# -- construction and configuration ---------------------------------------------------------
@pytest.mark.parametrize("node", [0, 128])
def test_a_node_id_outside_1_to_127_is_refused_by_number(node: int) -> None:
    bus = can.Bus(interface="virtual", channel=f"cia402-exact-{uuid.uuid4()}")
    try:
        with pytest.raises(ValueError) as err:
            Cia402Drive(bus, node)
        assert str(err.value) == f"node id {node} outside 1..127"
        assert Cia402Drive(bus, 127).id == 127 and Cia402Drive(bus, 1).id == 1
    finally:
        bus.shutdown()


def test_an_si_unit_the_link_cannot_decode_is_refused_with_its_field_name() -> None:
    with pytest.raises(ValueError) as err:
        Cia402Config(position_unit=0x00FF0000)
    assert str(err.value).startswith("position_unit: ")
    with pytest.raises(ValueError) as err:
        Cia402Config(velocity_unit=0x00FF0000)
    assert str(err.value).startswith("velocity_unit: ")
    assert Cia402Config(position_unit=POINT_ONE_DEGREE).position_unit == POINT_ONE_DEGREE


def test_the_si_unit_objects_exist_read_only_exactly_when_configured(bench) -> None:
    plain = bench()
    assert abort_code(plain.upload(0x60A8)) == ABORT_NO_OBJECT
    assert abort_code(plain.upload(0x60A9)) == ABORT_NO_OBJECT
    b = bench(Cia402Config(position_unit=POINT_ONE_DEGREE, velocity_unit=MILLI_RPM))
    assert (b.read(0x60A8), b.read(0x60A9)) == (POINT_ONE_DEGREE, MILLI_RPM)
    assert abort_code(b.download(0x60A8, 0, 0, 4)) == ABORT_READ_ONLY


def test_position_and_velocity_are_scaled_to_their_units_and_offset(bench) -> None:
    b = bench(Cia402Config(position_unit=POINT_ONE_DEGREE, velocity_unit=MILLI_RPM,
                           position_offset=1000))
    b.operational_enabled()
    b.write(0x6071, 0, 5000, 2)  # 10 A
    for _ in range(20):
        b.tick(0.01)
    fb = b.drive.plant.feedback()
    assert fb.counts > 100 and fb.velocity > 0.3
    degrees = fb.counts * 2 * math.pi / 16384 * 180 / math.pi
    assert b.read(0x6064, signed=True) == round(degrees * 10) + 1000
    assert b.read(0x606C, signed=True) == round(fb.velocity * 60 / (2 * math.pi) * 1000)


def test_increments_are_offset_by_position_offset_not_against_it(bench) -> None:
    b = bench(Cia402Config(position_offset=-5000))
    assert b.read(0x6064, signed=True) == b.drive.plant.feedback().counts - 5000


# -- what a reset restores -------------------------------------------------------------------
def test_reset_node_restores_every_live_object_and_the_boot_values(bench) -> None:
    b = bench(Cia402Config(rated_torque=300, torque_constant=2.5))
    b.operational_enabled()
    b.write(0x6071, 0, 250, 2)
    b.send(0x000, bytes([0x81, 1]))
    assert [b.read(i) for i in (0x6040, 0x6061, 0x6071, 0x603F)] == [0, 0, 0, 0]
    assert b.read(0x6076) == 300 and b.read(0x2000) == 2_500_000  # uNm/A
    assert b.read(0x608F, 1) == 16384
    assert b.read(0x6041) & 0x0800 == 0  # not limited after a reset


def test_the_encoder_increments_per_revolution_are_the_plant_encoder_s() -> None:
    bus = can.Bus(interface="virtual", channel=f"cia402-exact-{uuid.uuid4()}")
    try:
        plant = PlantParams(encoder=EncoderParams(counts_per_rev=4000))
        drive = Cia402Drive(bus, 1, plant=plant)
        assert drive._get(0x608F, 1) == 4000  # what an SDO upload of 0x608F:01 reads
    finally:
        bus.shutdown()


def test_reset_communication_restores_the_heartbeat_time(bench) -> None:
    b = bench(Cia402Config(heartbeat_ms=250))
    b.write(0x1017, 0, 20, 2)
    b.send(0x000, bytes([0x82, 1]))
    assert b.read(0x1017) == 250


# -- counters ----------------------------------------------------------------------------------
def test_every_counter_counts_each_event_once(bench) -> None:
    b = bench()
    b.send(0x201, struct.pack("<Hh", 0x06, 0))  # pre-operational: not processed
    b.send(0x201, struct.pack("<Hh", 0x06, 0))
    b.send(0x000, bytes([0x01, 1]))
    b.send(0x000, bytes([0x01, 1]))
    b.write(0x6060, 0, 10, 1)
    for _ in range(2):
        b.send(0x201, struct.pack("<H", 0x06))  # short
        b.send(0x201, struct.pack("<HhB", 0x06, 0, 0))  # long: processed
    b.send(*SYNC, dt=0.001)
    b.send(*SYNC, dt=0.001)
    for cw in (0x07, 0x0F):
        b.write(0x6040, 0, cw, 2)
    b.write(0x6072, 0, 100, 2)
    for target in (500, 0, 500):  # clamped twice, with a release between
        b.send(0x201, struct.pack("<Hh", 0x0F, target))
        b.send(*SYNC, dt=0.001)
        b.tick(0.0)
    b.drive.inject_fault(0x5000)
    b.tick(0.001)
    b.write(0x6040, 0, 0x80, 2)  # fault reset
    b.drive.inject_fault(0x5000)
    b.tick(0.001)
    b.send(0x000, bytes([0x02, 1]))
    b.send(*SYNC, dt=0.001)
    b.send(*SYNC, dt=0.001)
    assert {k: v for k, v in b.drive.counts.items() if not k.startswith("plant")} == {
        "rpdo_not_operational": 2, "nmt_0x01": 2, "rpdo_bad_length": 4, "rpdo": 5,
        "sync": 5, "tpdo": 10, "torque_clamped": 2, "fault_5000": 2, "nmt_0x02": 1,
        "ignored_stopped": 2}


def test_a_send_the_bus_refuses_is_counted_each_time(bench, monkeypatch) -> None:
    b = bench(Cia402Config(heartbeat_ms=10))
    refuse_sends(monkeypatch, b.drive.bus)
    b.tick(0.0)
    b.tick(0.01)
    assert b.drive.counts["send_error"] == 2


def test_frames_go_out_on_standard_ids(bench) -> None:
    b = bench()
    b.frames()
    b.drive.tick(0.0)
    msg = b.master.recv(0.0)
    assert (msg.arbitration_id, msg.is_extended_id) == (0x701, False)


def test_remote_and_error_frames_are_not_requests(bench) -> None:
    b = bench()
    b.frames()
    for kw in ({"is_remote_frame": True}, {"is_error_frame": True}):
        b.drive.handle(can.Message(arbitration_id=0x601, dlc=8, is_extended_id=False, **kw),
                       0.0)
    assert b.frames() == [] and b.drive.counts == Counter()


# -- faults ---------------------------------------------------------------------------------
@pytest.mark.parametrize("code, register", [
    (0x8130, 0x11), (0x8210, 0x11), (0x8700, 0x11), (0x8300, 0x01),
    (0x8101, 0x11), (0x2310, 0x03), (0x2311, 0x03), (0x3210, 0x01), (0x5000, 0x01)])
def test_a_fault_sets_the_error_register_bits_of_its_code(bench, code: int,
                                                          register: int) -> None:
    b = bench()
    b.operational_enabled()
    b.drive.inject_fault(code)
    assert b.drive.power.state is PowerState.OPERATION_ENABLED  # at the next tick
    assert emcys(b.tick(0.001)) == [(code, register)]
    assert (b.read(0x603F), b.read(0x1001)) == (code, register)
    assert b.drive.emcy_sent == [code]


def test_the_sync_watch_trips_one_step_past_its_timeout_not_at_it(bench) -> None:
    b = bench(Cia402Config(sync_timeout_ms=62.5))
    b.operational_enabled()
    b.send(*SYNC, dt=0.25)
    b.tick(0.0625)  # exactly the timeout after the SYNC
    assert b.drive.power.state is PowerState.OPERATION_ENABLED
    assert emcys(b.tick(1e-6)) == [(EMCY_SYNC, 0x11)]


def test_the_heartbeat_consumer_trips_past_its_time_and_other_traffic_does_not_feed_it(bench):
    b = bench()
    b.write(0x1016, 1, 0x7F << 16 | 125, 4)  # master 127, 125 ms
    b.operational_enabled()
    b.send(0x77F, b"\x05", dt=0.25)
    b.send(0x123, b"\x00", dt=0.0625)  # not the master's heartbeat
    b.tick(0.0625)  # exactly 125 ms after it
    assert b.drive.power.state is PowerState.OPERATION_ENABLED
    assert emcys(b.tick(1e-6)) == [(EMCY_HEARTBEAT, 0x11)]
    assert emcys(b.tick(0.5)) == []  # tripped once; the consumer waits for the master


# -- NMT while enabled --------------------------------------------------------------------------
def test_a_repeated_start_keeps_the_drive_enabled_and_its_pending_set_point(bench) -> None:
    b = bench()
    b.operational_enabled()
    b.send(0x201, struct.pack("<Hh", 0x0F, 500))
    b.send(0x000, bytes([0x01, 0]))  # start again, broadcast
    assert b.drive.power.state is PowerState.OPERATION_ENABLED
    b.send(*SYNC, dt=0.001)
    assert b.read(0x6071) == 500


def test_leaving_operational_while_enabled_writes_controlword_zero(bench) -> None:
    b = bench()
    b.operational_enabled()
    b.send(0x000, bytes([0x80, 1]))
    assert b.drive.power.state is PowerState.SWITCH_ON_DISABLED
    assert b.read(0x6040) == 0


# -- the output -------------------------------------------------------------------------------
def test_enabled_outside_cst_drives_no_current_and_a_disable_clears_the_limit_flag(bench):
    b = bench()
    b.operational_enabled(mode=0)  # no mode of operation chosen
    b.write(0x6071, 0, 1000, 2)
    b.tick(0.001)
    b.tick(0.001)
    assert b.drive.plant.current == 0.0 and b.read(0x6041) & 0x1000 == 0
    b.write(0x6060, 0, 10, 1)
    b.write(0x6072, 0, 100, 2)
    b.tick(0.001)
    b.tick(0.001)
    assert b.read(0x6041) & 0x0800 and b.drive.plant.current == pytest.approx(0.2)
    b.write(0x6040, 0, 0x06, 2)  # shut down: output off
    b.tick(0.001)
    assert b.read(0x6041) & 0x0800 == 0


def test_target_torque_by_sdo_and_a_zero_rated_torque_is_refused(bench) -> None:
    b = bench()
    b.operational_enabled()
    b.write(0x6071, 0, -250, 2)
    assert b.read(0x6071, signed=True) == -250
    b.tick(0.001)
    b.tick(0.001)
    assert b.drive.plant.current == pytest.approx(-0.5)
    assert abort_code(b.download(0x6076, 0, 0, 4)) == ABORT_VALUE_TOO_LOW
    assert abort_code(b.download(0x2000, 0, 0, 4)) == ABORT_VALUE_TOO_LOW


def test_the_controlword_read_back_is_the_one_an_rpdo_applied(bench) -> None:
    b = bench()
    b.send(0x000, bytes([0x01, 1]))
    b.send(0x201, struct.pack("<Hh", 0x06, 0))
    b.send(*SYNC, dt=0.001)
    assert b.read(0x6040) == 0x06


# -- PDO configuration --------------------------------------------------------------------------
def test_the_first_rpdo_refuses_an_rtr_only_type_and_a_new_cob_id_while_valid(bench) -> None:
    b = bench()
    assert abort_code(b.download(0x1400, 2, 0xFD, 1)) == ABORT_VALUE_RANGE
    assert abort_code(b.download(0x1400, 1, 0x301, 4)) == ABORT_VALUE_RANGE
    b.write(0x1400, 1, 0x201, 4)  # its own COB-ID again: accepted
    b.write(0x1800, 1, 0x40000181, 4)  # the same 11 bits with a flag: accepted
    assert abort_code(b.download(0x1600, 0, 1, 1)) == 0x06010000  # mapped while valid


def test_a_mapping_too_long_for_eight_bytes_is_refused_when_sub_0_is_written(bench) -> None:
    b = bench()
    b.write(0x1800, 1, 0x80000181, 4)
    b.write(0x1A00, 0, 0, 1)
    for sub, entry in ((1, 0x60640020), (2, 0x606C0020), (3, 0x60410010)):
        b.write(0x1A00, sub, entry, 4)
    assert abort_code(b.download(0x1A00, 0, 3, 1)) == ABORT_PDO_LENGTH
    b.write(0x1A00, 0, 2, 1)  # 64 bits: fits
    b.write(0x1800, 1, 0x181, 4)
    b.send(0x000, bytes([0x01, 1]))
    b.frames()
    frames = dict(b.send(*SYNC, dt=0.001))
    assert struct.unpack("<ii", frames[0x181]) == (b.read(0x6064, signed=True),
                                                   b.read(0x606C, signed=True))


def test_an_rpdo_mapping_another_object_writes_it(bench) -> None:
    b = bench()
    b.remap(0x1400, [0x60720010])
    b.send(0x000, bytes([0x01, 1]))
    b.send(0x201, struct.pack("<H", 1234))
    b.send(*SYNC, dt=0.001)
    assert b.read(0x6072) == 1234
    assert b.drive.counts["rpdo"] == 1 and b.drive.counts["rpdo_refused"] == 0


def test_eight_one_byte_entries_fill_a_pdo_and_a_read_only_one_is_refused_in_an_rpdo(bench):
    b = bench()
    b.remap(0x1801, [0x60610008] * 8)
    assert b.read(0x1A01) == 8
    b.write(0x1400, 1, 0x80000201, 4)
    b.write(0x1600, 0, 0, 1)
    # the statusword is read-only: no PDO can write it
    assert abort_code(b.download(0x1600, 1, 0x60410010, 4)) == 0x06040041


def test_an_rpdo_value_the_object_refuses_is_counted_and_not_applied(bench) -> None:
    b = bench()
    b.remap(0x1400, [0x60600008])
    b.write(0x1400, 2, 255, 1)
    b.send(0x000, bytes([0x01, 1]))
    b.send(0x201, b"\x05")  # a mode this drive does not have
    b.send(0x201, b"\x05")
    assert b.drive.counts["rpdo_refused"] == 2 and b.read(0x6061) == 0
    b.send(0x201, b"\x0a")
    assert b.read(0x6061) == 10


def test_a_mode_or_fault_write_does_not_restart_the_pdo_timers(bench) -> None:
    b = bench()
    b.write(0x1800, 2, 255, 1)
    b.write(0x1800, 5, 1000, 2)  # event timer 1 s
    b.send(0x000, bytes([0x01, 1]))
    assert 0x181 in dict(b.tick(0.001))
    b.write(0x6060, 0, 10, 1)
    b.write(0x2001, 0, 0, 2)  # no fault
    assert 0x181 not in dict(b.tick(0.001))
    b.write(0x1017, 0, 100, 2)  # a communication parameter: the timers start again
    assert 0x181 in dict(b.tick(0.001))


def test_actual_velocity_and_torque_saturate_at_their_integer_ranges(bench, monkeypatch):
    b = bench()
    for v, expect in ((1e12, 2**31 - 1), (-1e12, -2**31)):
        monkeypatch.setattr(b.drive.plant, "feedback", lambda v=v: Feedback(0, v))
        assert b.read(0x606C, signed=True) == expect
    for current, expect in ((1e6, 32767), (-1e6, -32768)):
        b.drive.plant.current = current
        assert b.read(0x6077, signed=True) == expect


def test_an_acyclic_synchronous_tpdo_goes_out_at_a_sync_only_when_it_changed(bench) -> None:
    b = bench()
    b.write(0x1800, 2, 0, 1)
    b.send(0x000, bytes([0x01, 1]))
    b.frames()
    sent = []
    for cw in (None, None, 0x06, None):
        if cw is not None:
            b.write(0x6040, 0, cw, 2)
        sent.append(0x181 in tpdos(b.send(*SYNC, dt=0.001)))
    assert sent == [True, False, True, False]


def test_event_tpdo_inhibit_and_timer_at_their_exact_times(bench) -> None:
    b = bench()
    b.write(0x1800, 2, 255, 1)
    b.write(0x1800, 3, 625, 2)  # inhibit 62.5 ms
    b.write(0x1800, 5, 125, 2)  # event timer 125 ms
    b.send(0x000, bytes([0x01, 1]), dt=0.25)
    assert 0x181 in dict(b.tick(0.0))
    b.write(0x6040, 0, 0x06, 2)  # a change, inside the inhibit time
    assert 0x181 not in dict(b.tick(0.0625 - 2**-20))
    assert 0x181 in dict(b.tick(2**-20))  # at the inhibit time: sent
    assert 0x181 not in dict(b.tick(0.125 - 2**-20))
    assert 0x181 in dict(b.tick(2**-20))  # at the event time: sent unchanged


# -- the serving loop ---------------------------------------------------------------------------
def test_serve_boots_every_drive_then_hands_each_frame_to_all_and_ticks(monkeypatch) -> None:
    channel = f"cia402-serve-{uuid.uuid4()}"
    bus, master = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    now = [0.0]
    try:
        drives = [Cia402Drive(bus, n, Cia402Config(heartbeat_ms=0, poll_ms=p),
                              clock=lambda: now[0]) for n, p in ((1, 2.0), (2, 0.5))]
        master.send(can.Message(arbitration_id=0x000, data=bytes([0x01, 0]),
                                is_extended_id=False))
        master.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        waits = []
        recv = bus.recv

        def timed(timeout: float | None = None) -> can.Message | None:
            waits.append(timeout)
            return recv(timeout=timeout)
        monkeypatch.setattr(bus, "recv", timed)
        asked = [0]

        def stop() -> bool:
            asked[0] += 1
            now[0] += 0.001
            return asked[0] > 2
        serve(bus, drives, stop, clock=lambda: now[0])
        cobs = [m.arbitration_id for m in iter(lambda: master.recv(0.0), None)]
        assert cobs == [0x701, 0x702, 0x181, 0x281, 0x182, 0x282]
        assert [d.counts["sync"] for d in drives] == [1, 1]
        assert waits == [0.0005, 0.0, 0.0, 0.0005]  # the shortest poll of the drives
        assert drives[0].plant_clock.t == pytest.approx(0.002)  # ticked on the last pass
    finally:
        bus.shutdown()
        master.shutdown()


def test_run_serves_its_own_drive(bench) -> None:
    b = bench()
    b.frames()
    b.master.send(can.Message(arbitration_id=0x000, data=bytes([0x01, 1]),
                              is_extended_id=False))
    passes = iter((False, True))
    b.t = 0.375
    b.drive.run(lambda: next(passes))
    assert b.frames()[0] == (0x701, b"\x00")  # booted again by run
    assert b.drive.nmt == 0x05
    assert b.drive.plant_clock.t == 0.375  # on the drive's own clock


def test_what_the_drive_tells_its_operator(bench, caplog, monkeypatch) -> None:
    caplog.set_level(logging.DEBUG, logger="drive-emulator.cia402")
    b = bench()
    b.operational_enabled()
    b.drive.inject_fault(0x5000)
    b.tick(0.001)
    b.write(0x6040, 0, 0x80, 2)
    for cw in (0x06, 0x07, 0x0F):
        b.write(0x6040, 0, cw, 2)
    b.send(0x000, bytes([0x80, 1]))
    refuse_sends(monkeypatch, b.drive.bus)
    b.send(0x000, bytes([0x81, 1]))
    enabling = ["node 1: SWITCH ON DISABLED -> READY TO SWITCH ON",
                "node 1: READY TO SWITCH ON -> SWITCHED ON",
                "node 1: SWITCHED ON -> OPERATION ENABLED"]
    assert caplog.messages == [
        "node 1: boot-up, pre-operational", *enabling,
        "node 1: fault 0x5000, output off",  # the reaction's end is the tick's, not said
        "node 1: FAULT -> SWITCH ON DISABLED", *enabling,
        "node 1: left operational while enabled: disable voltage",
        "node 1: OPERATION ENABLED -> SWITCH ON DISABLED",
        "send failed: Transmit buffer full",  # the boot-up after the reset
        "node 1: boot-up, pre-operational"]
