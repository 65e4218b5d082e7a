"""The cia402 link's cycle (SYNC -> TPDO1, TPDO2 of every node -> RPDO1) on a scripted bus:
each frame arrives at a set time on the link's own clock, so what the cycle takes for fresh,
what it counts, what it trips on and which frames it sends are judged exactly, with no drive
thread (tests/test_cia402_link.py runs the same link against the emulated drive).

The PDO bytes here are packed by hand from the EDS's default mapping, not by the link's codec:
a mapping the link got wrong would be a test that fails, not one that agrees with itself."""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from contextlib import contextmanager

import can
import pytest

from sarcd.link.base import FrameSpec, LinkError
from sarcd.link.cia402 import Cia402Link, Cia402LinkConfig
from sarcd.link.cia402_units import encode, position_unit, velocity_unit
from tests.timeline import Timeline

NODES = (1, 2)
CPR = 4096
RATED_NM = 0.5  # 0x6076 as arm reads it
# Statuswords: OPERATION ENABLED with bit 12 (following the target) and bit 9 (remote).
FOLLOWING, NOT_FOLLOWING, SWITCHED_ON, QUICK_STOP, FAULT = \
    0x1237, 0x0237, 0x1233, 0x1207, 0x0218


@contextmanager
def cycle_link(cfg: Cia402LinkConfig | None = None, nodes: tuple[int, ...] = NODES
               ) -> Iterator[tuple[Cia402Link, Timeline]]:
    """The link as arm leaves it (the drive's resolution and rated torque read), no arm."""
    bus = Timeline()
    link = Cia402Link(bus, nodes, 0.001, cfg, clock=bus.clock)
    for node in link.n.values():
        node.counts_per_rev, node.rated_torque = CPR, RATED_NM
    try:
        yield link, bus
    finally:
        bus.shutdown()


def feedback(bus: Timeline, t: float, nid: int, sw: int = FOLLOWING, pos: int = 0,
             vel: int = 0, pdos: str = "12") -> None:
    """TPDO1 (statusword, position actual) and TPDO2 (velocity actual, torque actual)."""
    if "1" in pdos:
        bus.put(t, 0x180 + nid, struct.pack("<Hi", sw, pos))
    if "2" in pdos:
        bus.put(t, 0x280 + nid, struct.pack("<ih", vel, -123))  # a torque actual: unused


def emcy(bus: Timeline, t: float, nid: int, code: int, register: int, size: int = 8) -> None:
    bus.put(t, 0x080 + nid, struct.pack("<HB5x", code, register)[:size])


def sent(bus: Timeline) -> list[tuple[int, bytes]]:
    return [(m.arbitration_id, bytes(m.data)) for m in bus.sent]


def one_cycle(link: Cia402Link, bus: Timeline, t: float = 1.0) -> dict:
    bus.t = t
    link.start_cycle(1)
    return link.collect(t + 0.0009)


# -- the frames the link declares (the bus-load check and the kernel receive filters) -------

def test_the_frames_are_every_cyclic_pdo_and_the_sync_with_each_nodes_own_ids():
    cfg = Cia402LinkConfig(master_id=100, heartbeat_ms=40, drive_heartbeat_ms=0)
    with cycle_link(cfg, nodes=(1, 3)) as (link, _bus):
        frames = link.frames()
    per_node = [[FrameSpec(0x200 + n, 4, per_cycle=1.0), FrameSpec(0x180 + n, 6, per_cycle=1.0),
                 FrameSpec(0x280 + n, 6, per_cycle=1.0), FrameSpec(0x080 + n, 8),
                 FrameSpec(0x580 + n, 8), FrameSpec(0x700 + n, 1, rate_hz=0.0)]
                for n in (1, 3)]
    assert frames == [FrameSpec(0x080, 0, per_cycle=1.0),
                      FrameSpec(0x764, 1, rate_hz=25.0, rx=False), *per_node[0], *per_node[1]]
    with cycle_link(Cia402LinkConfig(drive_heartbeat_ms=20), nodes=(5,)) as (link, _bus):
        assert link.frames()[-1] == FrameSpec(0x705, 1, rate_hz=50.0)


# -- start_cycle ----------------------------------------------------------------------------

def test_a_cycle_starts_with_the_masters_heartbeat_when_due_and_the_sync():
    with cycle_link(Cia402LinkConfig(master_id=100, heartbeat_ms=50)) as (link, bus):
        for k, t in enumerate((1.0, 1.0499, 1.0502), start=1):
            bus.t = t
            link.start_cycle(k)
        frames = bus.sent
    assert sent(bus) == [(0x764, b"\x05"), (0x080, b""),  # 1.0: the heartbeat is due
                         (0x080, b""),  # 1.0499: 49.9 ms since it, not due
                         (0x764, b"\x05"), (0x080, b"")]  # 1.0502: due again
    assert {(m.is_extended_id, m.is_remote_frame) for m in frames} == {(False, False)}


def test_the_masters_heartbeat_is_due_at_exactly_its_period():
    with cycle_link(Cia402LinkConfig(heartbeat_ms=125)) as (link, bus):
        link.clock = lambda: bus.t  # a clock that reads 1.0 and 1.125 exactly
        for k, t in enumerate((1.0, 1.125), start=1):
            bus.t = t
            link.start_cycle(k)
    assert [i for i, _ in sent(bus)] == [0x77F, 0x080, 0x77F, 0x080]


def test_what_is_queued_when_the_sync_goes_out_is_late_and_no_sample():
    """Cycle 1's answers arrive after its window; read at cycle 2's start they are a period
    old: counted late, and cycle 2 has no sample from them."""
    with cycle_link(nodes=(1,)) as (link, bus):
        feedback(bus, 1.0012, 1, pos=100)
        bus.t = 1.002
        link.start_cycle(2)
        assert link.collect(1.0029) == {}
    assert dict(link.bad_frames) == {"late": 2}


def test_a_new_cycle_forgets_the_last_cycles_pdos():
    """Cycle 2 brings TPDO1 only: its sample must not be completed by cycle 1's TPDO2."""
    with cycle_link(nodes=(1,)) as (link, bus):
        feedback(bus, 1.0002, 1, pos=100, vel=50)
        assert list(one_cycle(link, bus, 1.0)) == [1]
        feedback(bus, 1.0012, 1, pos=101, pdos="1")
        assert one_cycle(link, bus, 1.001) == {}


def test_a_receive_that_fails_is_a_bus_error_at_the_start_and_in_the_collect():
    for step in ("start", "collect"):
        with cycle_link() as (link, bus):
            if step == "collect":
                link.start_cycle(1)

            def down(timeout: float | None = None) -> can.Message | None:
                raise can.CanOperationError("Network is down")

            bus.recv = down
            with pytest.raises(LinkError) as err:
                link.start_cycle(2) if step == "start" else link.collect(1.0)
        assert (err.value.node, err.value.kind, err.value.detail) == (
            None, "BusError", "Network is down")


def test_a_send_that_fails_is_counted_and_the_cycle_goes_on(caplog):
    with cycle_link() as (link, bus):
        def full(msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("Transmit buffer full")

        bus.send = full
        with caplog.at_level("DEBUG", logger="sarcd.cia402"):
            link.start_cycle(1)  # the heartbeat and the SYNC
            link.command(1, 1.0, True)
    assert link.send_errors == 3
    assert [r.getMessage() for r in caplog.records] == ["send failed: Transmit buffer full"] * 3


# -- collect --------------------------------------------------------------------------------

def test_a_node_is_sampled_with_both_its_pdos_and_missed_without_either():
    with cycle_link(nodes=(1, 2, 3)) as (link, bus):
        feedback(bus, 1.0003, 1)
        feedback(bus, 1.0001, 2, pdos="1")
        feedback(bus, 1.0002, 3, pdos="2")
        got = one_cycle(link, bus, 1.0)
        waited_to = bus.t
    assert sorted(got) == [1]
    assert 1.0009 <= waited_to < 1.00091  # the window, waited for the missing nodes


def test_the_collect_ends_once_every_node_has_answered():
    with cycle_link() as (link, bus):
        feedback(bus, 1.0002, 1)
        feedback(bus, 1.0004, 2)
        emcy(bus, 1.0006, 1, 0x2310, 0x03)  # still in the window: left for later
        got = one_cycle(link, bus, 1.0)
        assert sorted(got) == [1, 2] and bus.t == pytest.approx(1.0004, abs=1e-5)
        assert len(bus.arrivals) == 1 and got[1].t_rx < got[2].t_rx


def test_answers_queued_before_a_stalled_collect_are_taken_past_its_deadline():
    """The SYNC went out at 1.0; this process was then preempted until 1.0025, past the
    0.9 ms window. The answers came in time and wait in the socket: this cycle's own."""
    with cycle_link() as (link, bus):
        bus.t = 1.0
        link.start_cycle(1)
        feedback(bus, 1.0003, 1, pos=7)
        feedback(bus, 1.0004, 2, pos=9)
        bus.t = 1.0025
        got = link.collect(1.0009)
    assert sorted(got) == [1, 2] and got[2].q == pytest.approx(9.5 * 2 * math.pi / CPR)
    assert got[1].t_rx > 1.0025  # judged by when the link read it


# -- the sample -----------------------------------------------------------------------------

def test_increments_become_rad_and_rad_per_s_through_the_resolution():
    with cycle_link(nodes=(1,)) as (link, bus):
        feedback(bus, 1.0002, 1, pos=-1000, vel=-2048)
        s = one_cycle(link, bus)[1]
    assert s.q == pytest.approx(-999.5 * 2 * math.pi / CPR, rel=1e-12)  # a count's centre
    assert s.qdot == pytest.approx(-math.pi, rel=1e-12)  # half a revolution per second back


def test_the_drives_si_units_convert_position_and_velocity():
    with cycle_link(nodes=(1,)) as (link, bus):
        node = link.n[1]
        node.position_unit = position_unit(encode(-3, 0x10))  # mrad
        node.velocity_unit = velocity_unit(encode(-1, 0xB4, 0x47))  # 0.1 rpm
        feedback(bus, 1.0002, 1, pos=1500, vel=600)
        s = one_cycle(link, bus)[1]
    assert s.q == pytest.approx(1.5, rel=1e-12)
    assert s.qdot == pytest.approx(2 * math.pi, rel=1e-12)  # 60 rpm


def test_the_position_is_extended_across_the_int32_roll_over():
    with cycle_link(nodes=(1,)) as (link, bus):
        feedback(bus, 1.0002, 1, pos=2**31 - 10)
        one_cycle(link, bus, 1.0)
        feedback(bus, 1.0012, 1, pos=-(2**31) + 10)  # 20 counts on, past the top
        q = one_cycle(link, bus, 1.001)[1].q
    assert q == pytest.approx((2**31 + 10.5) * 2 * math.pi / CPR, rel=1e-14)


@pytest.mark.parametrize(("sw", "enabled", "why"), [
    (FOLLOWING, True, None),
    (NOT_FOLLOWING, False,
     "statusword 0x0237: OPERATION ENABLED, bit 12 clear: not following the target torque"),
    (SWITCHED_ON, False, "statusword 0x1233: SWITCHED ON"),
    (QUICK_STOP, False, "statusword 0x1207: QUICK STOP ACTIVE"),
    (0x1240, False, "statusword 0x1240: SWITCH ON DISABLED"),
    (0x1001, False, "statusword 0x1001: UNKNOWN")])  # no state's pattern
def test_enabled_is_operation_enabled_and_following_and_else_says_why(sw, enabled, why):
    with cycle_link(nodes=(1,)) as (link, bus):
        feedback(bus, 1.0002, 1, sw=sw)
        s = one_cycle(link, bus)[1]
    assert (s.enabled, s.why_disabled, s.fault) == (enabled, why, None)


def test_the_statuswords_fault_bit_is_a_drive_fault_without_an_emcy():
    with cycle_link(nodes=(1,)) as (link, bus):
        feedback(bus, 1.0002, 1, sw=FAULT)
        s = one_cycle(link, bus)[1]
    assert (s.enabled, s.why_disabled) == (False, "statusword 0x0218: FAULT")
    assert s.fault == ("DriveFault", "node 1: statusword 0x0218 (FAULT), no EMCY")


@pytest.mark.parametrize(("code", "kind", "text"), [
    (0x2310, "DriveFault", "EMCY 0x2310 (Current)"),
    (0x7305, "EncoderError", "EMCY 0x7305"),  # 0x73xx: sensor
    (0x7300, "EncoderError", "EMCY 0x7300"),
    (0x7200, "DriveFault", "EMCY 0x7200"),
    (0x7400, "DriveFault", "EMCY 0x7400")])
def test_an_emcy_is_a_fault_of_the_sample_while_the_statusword_still_says_enabled(
        code, kind, text, caplog):
    with cycle_link(nodes=(1,)) as (link, bus):
        emcy(bus, 1.0001, 1, code, 0x8B, size=3)  # the least a drive may send
        feedback(bus, 1.0002, 1)
        with caplog.at_level("WARNING", logger="sarcd.cia402"):
            s = one_cycle(link, bus)[1]
    assert s.fault == (kind, f"node 1: statusword 0x1237 (OPERATION ENABLED), {text}")
    assert [r.getMessage() for r in caplog.records] == [f"node 1: {text}, error register 0x8B"]


@pytest.mark.parametrize(("register", "stands"), [(0x01, True), (0x81, True), (0x80, False),
                                                  (0x00, False)])
def test_an_error_reset_clears_the_emcy_unless_the_generic_error_bit_stands(register, stands,
                                                                           caplog):
    with cycle_link(nodes=(1,)) as (link, bus):
        emcy(bus, 1.0001, 1, 0x2310, 0x03)
        emcy(bus, 1.0002, 1, 0x0000, register)
        feedback(bus, 1.0003, 1)
        with caplog.at_level("WARNING", logger="sarcd.cia402"):
            s = one_cycle(link, bus)[1]
    assert (s.fault is not None) == stands
    assert len(caplog.records) == 1  # the error, not its reset


def test_an_emcy_too_short_to_carry_its_register_is_ignored():
    with cycle_link(nodes=(1,)) as (link, bus):
        emcy(bus, 1.0001, 1, 0x2310, 0x03, size=2)
        feedback(bus, 1.0002, 1)
        s = one_cycle(link, bus)[1]
    assert s.fault is None and link.n[1].emcy == 0 and not link.bad_frames


# -- what the cycle trips on, counts and ignores --------------------------------------------

@pytest.mark.parametrize(("state", "shows"), [(0x7F, "PRE-OPERATIONAL"), (0x04, "STOPPED"),
                                              (0x00, "boot-up"), (0xFF, "PRE-OPERATIONAL"),
                                              (0x33, "0x33")])
def test_a_drive_heartbeat_out_of_operational_trips_naming_the_state(state, shows):
    with cycle_link() as (link, bus):
        bus.put(1.0001, 0x702, bytes([state]))
        with pytest.raises(LinkError) as err:
            one_cycle(link, bus)
    assert (err.value.node, err.value.kind, err.value.detail) == (
        2, "DriveNmt", f"heartbeat shows {shows}, not OPERATIONAL")


def test_an_operational_heartbeat_with_its_toggle_bit_or_empty_is_no_trip():
    with cycle_link(nodes=(1,)) as (link, bus):
        for t, data in ((1.0001, b"\x05"), (1.00015, b"\x85"), (1.0002, b"")):
            bus.put(t, 0x701, data)
        feedback(bus, 1.0003, 1)
        assert list(one_cycle(link, bus)) == [1] and not link.bad_frames


@pytest.mark.parametrize("queued", [False, True])
@pytest.mark.parametrize(("can_id", "node", "detail"), [
    (0x080, None, "another SYNC producer on the bus"),
    (0x202, 2, "another master's RPDO on 0x202")])
def test_another_masters_sync_or_rpdo_is_a_conflict_fresh_or_queued(can_id, node, detail,
                                                                   queued):
    with cycle_link() as (link, bus):
        bus.put(0.9995 if queued else 1.0001, can_id, b"" if can_id == 0x080 else b"\0" * 4)
        with pytest.raises(LinkError) as err:
            one_cycle(link, bus)
    assert (err.value.node, err.value.kind, err.value.detail) == (
        node, "ControllerConflict", detail)


def test_frames_that_are_no_reading_are_counted_by_kind_or_passed_over():
    with cycle_link(cfg=Cia402LinkConfig(master_id=100), nodes=(1,)) as (link, bus):
        bus.put(0.9991, 0x181, b"\0" * 5)  # late and short: the length is what is wrong
        bus.put(1.0001, 0x181, b"\0" * 7)
        bus.put(1.0001, 0x281, b"")
        bus.put(1.0001, 0x123, b"\1")  # no frames of ours
        bus.put(1.0001, 0x7FF, b"\5")
        bus.put(1.0001, 0x764, b"\x05")  # our own heartbeat, handed back
        bus.put(1.0001, 0x581, b"\0" * 8)  # an SDO answer nobody asked for
        bus.put(1.0001, 0x181, b"", is_remote_frame=True)
        bus.put(1.0001, 0x080, b"", is_error_frame=True)  # no SYNC: an error frame
        bus.put(1.0001, 0x201, b"", is_remote_frame=True)  # no RPDO: a request
        feedback(bus, 1.0002, 1, pos=5)
        got = one_cycle(link, bus)
    assert dict(link.bad_frames) == {"wrong_length": 3, "unknown_id": 2}
    assert got[1].q == pytest.approx(5.5 * 2 * math.pi / CPR)


# -- command and disarm ---------------------------------------------------------------------

@pytest.mark.parametrize(("current", "enable", "cw", "torque"), [
    (1.0, True, 0x0F, 200),  # 1 A x 0.1 Nm/A = 0.1 Nm: 200 thousandths of 0.5 Nm
    (-2.5, True, 0x0F, -500),
    (100.0, True, 0x0F, 20000),
    (0.0126, True, 0x0F, 3),  # 2.52 rounds to 3
    (0.0124, True, 0x0F, 2),
    (1e6, True, 0x0F, 32767), (-1e6, True, 0x0F, -32768),  # INT16 0x6071, at its ends
    (0.0, False, 0x07, 0)])  # not enabled: Switch on, operation disabled
def test_the_command_is_rpdo1_with_the_torque_in_thousandths_of_rated(current, enable, cw,
                                                                     torque):
    with cycle_link() as (link, bus):
        link.command(2, current, enable)
    assert sent(bus) == [(0x202, struct.pack("<Hh", cw, torque))]
    assert (bus.sent[0].dlc, link.n[2].controlword, link.n[1].controlword) == (4, cw, 0x0F)


@pytest.mark.parametrize(("stop", "cw"), [("quick_stop", 0x02), ("disable_operation", 0x07)])
def test_disarm_zeroes_the_torque_then_stops_each_with_a_sync_then_pre_operational(stop, cw):
    with cycle_link(Cia402LinkConfig(stop=stop)) as (link, bus):
        link.command(1, 3.0, True)
        link.command(2, 0.0, False)
        bus.sent.clear()
        link.disarm()
        first = sent(bus)
        bus.sent.clear()
        link.disarm()  # sent again: the stop from the first frame on, never Enable again
    zero = struct.pack("<Hh", 0x0F, 0), struct.pack("<Hh", 0x07, 0)
    stopped = struct.pack("<Hh", cw, 0)
    assert first == [(0x201, zero[0]), (0x202, zero[1]), (0x080, b""),
                     (0x201, stopped), (0x202, stopped), (0x080, b""),
                     (0x000, b"\x80\x01"), (0x000, b"\x80\x02")]
    assert sent(bus) == [(0x201, stopped), (0x202, stopped), (0x080, b""),
                         (0x201, stopped), (0x202, stopped), (0x080, b""),
                         (0x000, b"\x80\x01"), (0x000, b"\x80\x02")]
    assert link.send_errors == 0


def test_a_disarm_on_a_bus_that_refuses_tries_every_frame_and_counts_each():
    with cycle_link() as (link, bus):
        tried = []

        def full(msg: can.Message, timeout: float | None = None) -> None:
            tried.append(msg.arbitration_id)
            raise can.CanOperationError("Transmit buffer full")

        bus.send = full
        link.send_errors = 2
        link.disarm()
    assert tried == [0x201, 0x202, 0x080] * 2 + [0x000, 0x000]
    assert link.send_errors == 10 and link.n[1].controlword == 0x02


def test_a_disarm_that_fails_otherwise_never_raises_and_counts_itself(caplog):
    with cycle_link() as (link, bus):
        def broken(msg: can.Message, timeout: float | None = None) -> None:
            raise OSError(9, "Bad file descriptor")

        bus.send = broken
        link.send_errors = 4
        with caplog.at_level("ERROR", logger="sarcd.cia402"):
            link.disarm()
    assert link.send_errors == 5
    assert [r.getMessage() for r in caplog.records] == ["disarm: [Errno 9] Bad file descriptor"]
