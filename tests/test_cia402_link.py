"""sarcd's cia402 link against the emulated drive, in one process over a python-can virtual bus.

The closed loop here is a PD on position run by hand on the link's seam (start_cycle, collect,
command); bring-up failures are provoked in the drive's object dictionary; drive-side faults
(SYNC stopped, heartbeat lost, injected) must come back as Sample.fault with their EMCY named.
"""

from __future__ import annotations

import dataclasses
import struct
import time
from collections.abc import Callable

import can
import pytest
from canopen.sdo import SdoAbortedError

from drive_emulator.cia402 import NMT_PRE_OPERATIONAL, Cia402Config
from drive_emulator.cia402_power import PowerState
from sarcd.link.base import LinkError, Sample
from sarcd.link.cia402 import Cia402LinkConfig, interpolation_period
from sarcd.schema import ConfigError, build
from tests.cia402_rig import (
    ARM_S,
    PERIOD,
    SDO_S,
    Rig,
    cycles_until,
    last_sample,
    samples_of,
)
from tests.harness import wait_until


@pytest.mark.parametrize("echo", [False, True])
def test_bring_up_configures_the_drive_and_a_pd_loop_tracks_over_two_nodes(make_rig, echo):
    rig = make_rig(nodes=(1, 2), echo=echo)
    rig.link.arm(ARM_S)
    for d in rig.drives:
        assert d.power.state is PowerState.OPERATION_ENABLED
        assert d.mode == 10 and d.nmt == 0x05
        assert d._get(0x1006) == 4000 and (d._get(0x60C2, 1), d._get(0x60C2, 2)) == (4, -3)
        assert d._get(0x1016, 1) == 127 << 16 | 300
    assert rig.link.identity[1] == (0x00534152, 0x402)

    targets = {1: 0.2, 2: -0.3}

    def pd(nid: int, t: float, s: Sample) -> float:
        return 100.0 * (targets[nid] - s.q) - 15.0 * s.qdot

    # Until 1.5 s of plant time and 250 samples per node have passed: what the drive and the
    # link did, however long the machine took for it.
    hist = cycles_until(rig, lambda h: min(samples_of(h, nid) for nid in targets) >= 250 and
                        min(d.plant.time for d in rig.drives) >= 1.5, pd, patience=60.0,
                        batch=50)
    last = {nid: last_sample(hist, nid) for nid in targets}
    for nid, target in targets.items():
        # Coulomb friction 1.5 A against Kp 100 A/rad leaves up to 15 mrad stuck.
        assert abs(last[nid].q - target) < 0.03, (nid, last[nid])
        assert last[nid].enabled and last[nid].fault is None
        plant_q = rig.drives[nid - 1].plant.motor.q
        assert abs(plant_q - target) < 0.03
    assert rig.link.bad_frames["wrong_length"] == rig.link.bad_frames["unknown_id"] == 0
    assert rig.drives[0].counts["rpdo_bad_length"] == 0

    rig.link.disarm()
    for d in rig.drives:
        wait_until(lambda d=d: d.nmt == NMT_PRE_OPERATIONAL, "d.nmt == NMT_PRE_OPERATIONAL")
        assert d.power.state is PowerState.QUICK_STOP_ACTIVE and d.target == 0
        assert d.output_current() == 0.0


def test_disarm_with_disable_operation_leaves_switched_on(make_rig) -> None:
    rig = make_rig(Cia402LinkConfig(stop="disable_operation", sdo_timeout=SDO_S))
    rig.link.arm(ARM_S)
    rig.cycles(10, lambda n, t, s: 3.0)
    rig.link.disarm()
    d = rig.drives[0]
    wait_until(lambda: d.nmt == NMT_PRE_OPERATIONAL, "d.nmt == NMT_PRE_OPERATIONAL")
    assert d.power.state is PowerState.SWITCHED_ON and d.target == 0


def test_the_command_acts_one_sync_later(make_rig) -> None:
    rig = make_rig()
    rig.link.arm(ARM_S)
    d = rig.drives[0]
    rig.cycles(3)
    rig.link.command(1, 4.0, True)  # 4 A = 0.4 Nm = 2000 thousandths of 0.2 Nm
    time.sleep(0.05)
    assert d.target == 0  # held until the next SYNC
    rig.link.start_cycle(0)
    wait_until(lambda: d.target == 2000, "d.target == 2000")


def test_answers_already_queued_past_the_deadline_are_taken(make_rig) -> None:
    """A master preempted past its window still reads the TPDOs that answered this cycle's
    SYNC: they are fresh, and dropping them would count a miss the drive did not cause."""
    rig = make_rig()
    rig.link.arm(ARM_S)
    d = rig.drives[0]
    rig.cycles(3)
    for k in range(5):
        tpdos = d.counts["tpdo"]
        rig.link.start_cycle(k)
        # Both TPDOs answering this SYNC are on the bus (counted once sent) before the
        # master, "preempted", collects past its deadline.
        wait_until(lambda n=tpdos: d.counts["tpdo"] >= n + 2, "d.counts['tpdo'] >= n + 2")
        got = rig.link.collect(time.monotonic() - 1.0)
        assert 1 in got and got[1].enabled and got[1].fault is None, k
    assert rig.link.bad_frames["late"] == 0


def abort_on(index: int, code: int) -> Callable[..., None]:
    def refuse(**write) -> None:
        if write["index"] == index:
            raise SdoAbortedError(code)
    return refuse


@pytest.mark.parametrize(("index", "code"), [(0x1006, 0x08000020), (0x6060, 0x06090030),
                                             (0x1A00, 0x06040041)])
def test_an_sdo_abort_stops_the_bring_up_naming_node_object_and_code(make_rig, index, code):
    rig = make_rig()
    rig.drives[0].node.add_write_callback(abort_on(index, code))
    with pytest.raises(LinkError) as err:
        rig.link.arm(ARM_S)
    assert err.value.node == 1 and err.value.kind == "SdoAbort"
    assert f"0x{index:04X}" in err.value.detail and f"0x{code:08X}" in err.value.detail
    assert rig.drives[0].power.state is PowerState.SWITCH_ON_DISABLED  # never enabled


def test_a_wrong_device_type_is_refused(make_rig) -> None:
    rig = make_rig()
    rig.drives[0].node.data_store[0x1000] = {0: (0x00020191).to_bytes(4, "little")}  # 401
    with pytest.raises(LinkError) as err:
        rig.link.arm(ARM_S)
    assert (err.value.node, err.value.kind) == (1, "WrongDevice")
    assert "0x00020191" in err.value.detail and "profile 401" in err.value.detail


def test_a_mode_display_that_stays_is_a_refused_mode(make_rig, monkeypatch) -> None:
    rig = make_rig()
    d = rig.drives[0]
    live = d._live
    monkeypatch.setattr(d, "_live", lambda index: 0 if index == 0x6061 else live(index))
    with pytest.raises(LinkError) as err:
        rig.link.arm(ARM_S)
    assert (err.value.node, err.value.kind) == (1, "ModeRefused")
    assert "0x6061" in err.value.detail and "is 0" in err.value.detail


def test_no_drive_no_boot_up(make_rig) -> None:
    rig = make_rig(start=False)
    spy = can.Bus(interface="virtual", channel=rig.channel)
    try:
        with pytest.raises(LinkError) as err:
            rig.link.arm(0.4)
        assert (err.value.node, err.value.kind) == (1, "NoBootUp")
        sent = []
        msg = spy.recv(0.0)
        while msg is not None:
            sent.append((msg.arbitration_id, bytes(msg.data)))
            msg = spy.recv(0.0)
        assert (0x000, bytes([0x82, 1])) in sent  # it asked for a boot-up before giving up
    finally:
        spy.shutdown()


def test_a_drive_left_in_fault_is_reset_during_bring_up(make_rig) -> None:
    rig = make_rig()
    d = rig.drives[0]
    wait_until(lambda: d.nmt == NMT_PRE_OPERATIONAL, "d.nmt == NMT_PRE_OPERATIONAL")
    d.inject_fault(0x5530)
    wait_until(lambda: d.power.state is PowerState.FAULT, "d.power.state is PowerState.FAULT")
    rig.link.arm(ARM_S)
    assert d.power.state is PowerState.OPERATION_ENABLED
    assert d.power.transitions[-5:] == [14, 15, 2, 3, 4]


def test_a_drive_left_in_quick_stop_is_re_armed(make_rig) -> None:
    """The default stop leaves the drive in QUICK STOP ACTIVE (a 0x605A that stays there): the
    next run's bring-up must leave it by Disable voltage (transition 12); Shutdown alone was
    refused, and a restarted daemon could not arm the drive it had stopped."""
    rig = make_rig()
    d = rig.drives[0]
    rig.link.arm(ARM_S)
    rig.cycles(5)
    rig.link.disarm()
    wait_until(lambda: d.nmt == NMT_PRE_OPERATIONAL, "d.nmt == NMT_PRE_OPERATIONAL")
    assert d.power.state is PowerState.QUICK_STOP_ACTIVE
    rig.link.arm(ARM_S)
    assert d.power.state is PowerState.OPERATION_ENABLED
    assert d.power.transitions[-4:] == [12, 2, 3, 4]


def test_operation_enabled_without_the_following_bit_is_not_enabled(make_rig) -> None:
    """Statusword bit 12 clear in CST: the drive ignores the target torque. The sample says
    not enabled (the daemon's DriveDisabled check then trips), and the emulated drive, out of
    CST, puts out no torque."""
    rig = make_rig()
    d = rig.drives[0]
    rig.link.arm(ARM_S)
    # Samples counted, not cycles: a stalled drive thread misses a cycle's window.
    on = cycles_until(rig, lambda h: samples_of(h, 1) >= 5, lambda n, t, s: 2.0)
    assert last_sample(on, 1).enabled and d.output_current() > 0.0
    d.mode = 0  # another tool wrote 0x6060
    off = cycles_until(rig, lambda h: samples_of(h, 1) >= 5, lambda n, t, s: 2.0)
    assert d.power.state is PowerState.OPERATION_ENABLED
    s = last_sample(off, 1)
    assert not s.enabled and d.output_current() == 0.0
    assert s.why_disabled == ("statusword 0x0237: OPERATION ENABLED, bit 12 clear: not following "
                              "the target torque")


@pytest.mark.parametrize("increments,revs", [(0, 1), (3, 4), (10000, 3), (4096, 0)])
def test_an_encoder_resolution_under_one_count_is_refused(make_rig, increments, revs) -> None:
    """0x608F giving no whole count per revolution would divide by zero in the first sample."""
    rig = make_rig()
    store = rig.drives[0].node.data_store
    store[0x608F] = {1: increments.to_bytes(4, "little"), 2: revs.to_bytes(4, "little")}
    with pytest.raises(LinkError) as err:
        rig.link.arm(ARM_S)
    assert (err.value.node, err.value.kind) == (1, "BadParameter")
    assert err.value.detail == (f"0x608F position encoder resolution is {increments} increments "
                                f"per {revs} revolutions, not a whole number of counts per "
                                "revolution; set link.counts_per_rev")
    assert rig.drives[0].power.state is PowerState.SWITCH_ON_DISABLED


def test_a_drive_still_reacting_to_its_fault_is_reset_once_in_fault(make_rig,
                                                                     monkeypatch) -> None:
    """A fault reaction that takes 0.2 s (a braking ramp): a reset sent during it is ignored
    by the standard, so the link waits for FAULT before the rising edge of bit 7."""
    rig = make_rig()
    d = rig.drives[0]
    wait_until(lambda: d.nmt == NMT_PRE_OPERATIONAL, "d.nmt == NMT_PRE_OPERATIONAL")
    done = d.power.reaction_done
    t_end: list[float] = []
    monkeypatch.setattr(d.power, "reaction_done",
                        lambda: done() if t_end and time.monotonic() >= t_end[0] else None)
    d.inject_fault(0x5530)
    wait_until(lambda: d.power.state is PowerState.FAULT_REACTION_ACTIVE,
               "d.power.state is PowerState.FAULT_REACTION_ACTIVE")
    t_end.append(time.monotonic() + 0.2)
    rig.link.arm(ARM_S)
    assert d.power.state is PowerState.OPERATION_ENABLED
    assert d.power.transitions[-5:] == [14, 15, 2, 3, 4]


def has_fault(hist: list[dict[int, Sample]]) -> bool:
    return any(1 in h and h[1].fault for h in hist)


def last_fault(hist: list[dict[int, Sample]]) -> Sample:
    faulted = [h[1] for h in hist if 1 in h and h[1].fault]
    assert faulted, "no sample carried the fault"
    return faulted[-1]


def test_sync_stopped_trips_the_drive_and_the_sample_names_it(make_rig) -> None:
    # A SYNC watch longer than this VM's stalls of a thread (tests/harness.py STALL_S): only
    # the SYNC stopping trips it, not a late one. No heartbeat consumer: the master's
    # heartbeat, sent with the SYNC, stops too, and that trip (300 ms by default) would come
    # first.
    rig = make_rig(Cia402LinkConfig(consumer_ms=0, sdo_timeout=SDO_S),
                   Cia402Config(sync_timeout_ms=300.0))
    rig.link.arm(ARM_S)
    rig.cycles(20)
    d = rig.drives[0]
    assert d.power.output_on and d.power.state is PowerState.OPERATION_ENABLED
    assert d.emcy_sent == []
    # No SYNC for > 300 ms; the deadline is this test's patience, not the drive's timing.
    wait_until(lambda: d.power.state is PowerState.FAULT, "d.power.state is PowerState.FAULT")
    s = last_fault(cycles_until(rig, has_fault))
    assert s.fault[0] == "DriveFault" and "EMCY 0x8700" in s.fault[1]
    assert not s.enabled and d.output_current() == 0.0


def test_heartbeat_lost_trips_the_drive(make_rig, monkeypatch) -> None:
    # The drive's consumer time well above the master's 100 ms heartbeat period plus this
    # VM's stalls of a thread (tests/harness.py STALL_S): only a heartbeat gone trips it.
    rig = make_rig(Cia402LinkConfig(consumer_ms=400, sdo_timeout=SDO_S))
    rig.link.arm(ARM_S)
    d = rig.drives[0]
    # With the heartbeat alive, over more than the consumer time: not tripped.
    alive = rig.cycles(round(0.6 / PERIOD))
    assert d._t_master is not None  # the consumer is armed
    assert all(s.fault is None for h in alive for s in h.values())
    assert d.power.state is PowerState.OPERATION_ENABLED and d.emcy_sent == []
    monkeypatch.setattr(rig.link, "_send_heartbeat", lambda now: None)  # master "killed"
    # SYNC keeps coming: only the heartbeat is missing. Until a sample carries the fault, or
    # this test's patience runs out.
    s = last_fault(cycles_until(rig, has_fault, batch=25))
    assert s.fault[0] == "DriveFault" and "EMCY 0x8130" in s.fault[1]
    assert d.emcy_sent == [0x8130]
    # The master back: the drive resets the consumer's error (EMCY 0x0000, its fault's bits
    # still in the error register), and the fault still names the heartbeat.
    monkeypatch.undo()
    cycles_until(rig, lambda h: d.emcy_sent[1:] == [0x0000], batch=25)
    s = last_sample(cycles_until(rig, lambda h: samples_of(h, 1) >= 3), 1)  # after the reset
    assert s.fault is not None, s
    assert "FAULT" in s.fault[1] and "EMCY 0x8130" in s.fault[1], s.fault


@pytest.mark.parametrize(("code", "kind"), [(0x2310, "DriveFault"), (0x7305, "EncoderError")])
def test_an_injected_drive_fault_reaches_the_sample(make_rig, code, kind) -> None:
    rig = make_rig()
    rig.link.arm(ARM_S)
    rig.cycles(5, lambda n, t, s: 2.0)
    rig.drives[0].inject_fault(code)
    s = last_fault(cycles_until(rig, has_fault, lambda n, t, s: 2.0))
    assert s.fault[0] == kind and f"EMCY 0x{code:04X}" in s.fault[1]
    assert "FAULT" in s.fault[1] and not s.enabled


def test_another_sync_producer_is_a_conflict(make_rig) -> None:
    rig = make_rig()
    rig.link.arm(ARM_S)
    rig.cycles(3)
    rogue = can.Bus(interface="virtual", channel=rig.channel)
    try:
        rogue.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        with pytest.raises(LinkError) as err:
            rig.cycles(3)
        assert err.value.kind == "ControllerConflict" and err.value.node is None
    finally:
        rogue.shutdown()


@pytest.mark.parametrize(("frame", "kind", "detail"), [
    ((0x201, struct.pack("<Hh", 0x0F, 500)), "ControllerConflict",
     "another master's RPDO on 0x201"),
    ((0x701, bytes([0x7F])), "DriveNmt", "heartbeat shows PRE-OPERATIONAL, not OPERATIONAL"),
])
def test_another_master_or_a_drive_out_of_operational_trips(make_rig, frame, kind,
                                                             detail) -> None:
    """Another master's RPDO on our node, and a heartbeat of ours that leaves Operational (the
    PDOs stop), each a LinkError naming the node. The heartbeat is a forged one here: the
    link judges what it reads, whoever sent it."""
    rig = make_rig()
    rig.link.arm(ARM_S)
    rig.cycles(3)
    rogue = can.Bus(interface="virtual", channel=rig.channel)
    try:
        rogue.send(can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False))
        with pytest.raises(LinkError) as err:
            rig.cycles(50)
    finally:
        rogue.shutdown()
    assert (err.value.node, err.value.kind) == (1, kind)
    assert err.value.detail == detail


def test_a_disarm_sent_again_never_enables_again(make_rig) -> None:
    """The daemon sends a disarm again when a frame of it failed: its zero-torque round then
    carries the stop's controlword, not Enable operation (which would take the drive out of
    its quick stop, transition 16)."""
    rig = make_rig()
    rig.link.arm(ARM_S)
    rig.cycles(5, lambda n, t, s: 2.0)
    rig.link.disarm()
    got = disarm_frames(rig, (0x201,), 2)
    assert got == [(0x201, struct.pack("<Hh", 0x02, 0))] * 2


def disarm_frames(rig: Rig, ids: tuple[int, ...], n: int) -> list[tuple[int, bytes]]:
    """The first ``n`` frames with these IDs that a disarm puts on the bus, as a spy saw them."""
    spy = can.Bus(interface="virtual", channel=rig.channel)
    try:
        rig.link.disarm()
        got: list[tuple[int, bytes]] = []
        deadline = time.monotonic() + 5.0
        while len(got) < n and time.monotonic() < deadline:
            m = spy.recv(timeout=0.1)
            if m is not None and m.arbitration_id in ids:
                got.append((m.arbitration_id, bytes(m.data)))
    finally:
        spy.shutdown()
    return got


def test_disarm_zeroes_the_torque_before_the_stop(make_rig) -> None:
    """The order on the bus: RPDO1 with the running controlword and zero torque, SYNC, then
    the stop's controlword, SYNC, then NMT pre-operational."""
    rig = make_rig()
    rig.link.arm(ARM_S)
    rig.cycles(5, lambda n, t, s: 2.0)
    got = disarm_frames(rig, (0x201, 0x080, 0x000), 5)
    assert got == [(0x201, struct.pack("<Hh", 0x0F, 0)), (0x080, b""),
                   (0x201, struct.pack("<Hh", 0x02, 0)), (0x080, b""),
                   (0x000, bytes([0x80, 1]))]


def test_the_interpolation_period_is_its_coarsest_decimal_form() -> None:
    assert interpolation_period(0.001) == (1, -3)
    assert interpolation_period(0.004) == (4, -3)
    assert interpolation_period(0.0005) == (5, -4)


def test_the_link_options_are_a_schema_with_units_and_clear_errors() -> None:
    cfg = build(Cia402LinkConfig, {"stop": "disable_operation", "counts_per_rev": 4096})
    assert (cfg.stop, cfg.counts_per_rev) == ("disable_operation", 4096)
    with pytest.raises(ConfigError, match=r"cia402\.stop: must be one of"):
        build(Cia402LinkConfig, {"stop": "brake"}, "sarcd.yaml", "cia402")
    units = {f.name: f.metadata["unit"] for f in dataclasses.fields(Cia402LinkConfig)}
    assert units["torque_constant"] == "Nm/A" and units["consumer_ms"] == "ms"
    assert build(Cia402Config, {"sync_timeout_ms": 20}).sync_timeout_ms == 20.0


def test_an_error_reset_leaving_only_a_warning_bit_clears_the_emcy(make_rig) -> None:
    """EMCY 0x8100 (register 0x90: a manufacturer's warning and communication), then its reset
    0x0000 with the warning's bit 0x80 still standing and not the generic one: the error is
    gone, and a healthy drive's samples carry no fault."""
    rig = make_rig()
    rig.link.arm(ARM_S)
    rig.cycles(3)
    rogue = can.Bus(interface="virtual", channel=rig.channel)
    try:
        for code, register in ((0x8100, 0x90), (0x0000, 0x80)):
            rogue.send(can.Message(arbitration_id=0x081, data=struct.pack("<HB5x", code,
                                                                          register),
                                   is_extended_id=False))
        s = last_sample(cycles_until(rig, lambda h: samples_of(h, 1) >= 3), 1)
    finally:
        rogue.shutdown()
    assert s.fault is None and s.enabled, s
