"""sarcd's ODrive link against the emulated ODrive, in one process on the virtual bus.

The daemon is not involved: each test drives the seam by hand (start_cycle -> collect ->
law -> command), as the daemon will, and asserts on what the drives did and said.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace

import can
import pytest

from drive_emulator.odrive import ODriveAxis
from drive_emulator.odrive_state import (
    CLOSED_LOOP_CONTROL,
    DRV_FAULT,
    ESTOP_REQUESTED,
    IDLE,
    WATCHDOG_TIMER_EXPIRED,
)
from sarcd.frames.odrive import DBC_PATH, odrive_protocol
from sarcd.inspect.candump import format_line
from sarcd.link.base import LinkError, Sample
from sarcd.link.odrive import ODriveLink, ODriveLinkConfig, coarser_than_a_count, float32_step
from tests import timeline
from tests.harness import PATIENCE_S, new_channel, wait_until
from tests.odrive_harness import odrive_config, odrives

PROTO = odrive_protocol()
MODES = ["streamed", "rtr"]
# The armed rigs' heartbeat watch rides through such a stall (the link's default is 0.5 s):
# only the heartbeat test stops them for good.
HB_TIMEOUT_S = 2.0


def link_config(sampling: str, **kw: float) -> ODriveLinkConfig:
    return replace(ODriveLinkConfig(), sampling=sampling, encoder_ms=2.0, heartbeat_ms=20.0,
                   **kw)


def drive_config(sampling: str, **kw: object):
    # Streamed: 2 ms estimates; RTR: none unasked. Heartbeats at 20 ms keep the tests short.
    return odrive_config(encoder_ms=2.0 if sampling == "streamed" else 0.0,
                         heartbeat_ms=20.0, **kw)


@dataclass
class Run:
    cycles: int = 0
    misses: int = 0
    samples: list[dict[int, Sample]] | None = None


def pd_loop(link: ODriveLink, cycles: int | None, target: dict[int, float],
            period: float = 0.004, command: bool = True,
            until: Callable[[Run], bool] | None = None, patience: float = PATIENCE_S) -> Run:
    """A PD position loop (200 A/rad, 20 A s/rad) on absolute deadlines, held on a miss:
    ``cycles`` cycles, or with ``until`` as many as it takes for until(run) to hold (what the
    loop saw), failing after ``patience`` s."""
    run = Run(samples=[])
    current = dict.fromkeys(link.nodes, 0.0)
    t_next = time.monotonic()
    deadline = t_next + patience
    k = 0
    while (not until(run)) if until is not None else k < cycles:
        assert until is None or time.monotonic() < deadline, \
            f"not done after {run.cycles} cycles ({run.misses} samples missed)"
        k += 1
        link.start_cycle(k - 1)
        got = link.collect(t_next + 0.7 * period)
        run.cycles += 1
        run.misses += len(link.nodes) - len(got)
        run.samples.append(got)
        for n, s in got.items():
            current[n] = 200.0 * (target[n] - s.q) - 20.0 * s.qdot
        if command:
            for n in link.nodes:
                link.command(n, current[n], True)
        t_next += period
        while (left := t_next - time.monotonic()) < 0:
            t_next += period  # an overrun skips slots, never bursts
        time.sleep(left)
    return run


def faulted(run: Run) -> bool:
    """The last cycle's samples carry a fault."""
    return bool(run.samples) and any(s.fault for s in run.samples[-1].values())


@pytest.mark.parametrize("sampling", MODES)
def test_bring_up_and_a_pd_loop_tracks_on_two_nodes(sampling):
    ch = new_channel()
    nodes = (0, 3)
    with odrives(ch, nodes, drive_config(sampling)) as axes:
        bus = can.Bus(interface="virtual", channel=ch)
        link = ODriveLink(bus, nodes, link_config(sampling, heartbeat_timeout=HB_TIMEOUT_S))
        try:
            assert {a.axis.state for a in axes.values()} == {IDLE}
            link.arm(timeout=3.0)
            assert {a.axis.state for a in axes.values()} == {CLOSED_LOOP_CONTROL}

            def samples(run: Run, n: int) -> int:
                return sum(n in s for s in run.samples)
            # 300 samples of each node, however many cycles a loaded VM takes to bring them.
            run = pd_loop(link, None, {0: 0.5, 3: -0.3},
                          until=lambda r: min(samples(r, n) for n in nodes) >= 300)
            link.disarm()
            # What the drives' threads did with the frames sent, once they have read them all.
            wait_until(lambda: all(a.axis.state == IDLE and
                                   a.counts["Set_Input_Torque"] >= run.cycles + 2 and
                                   (sampling != "rtr" or
                                    a.counts["rtr_Get_Encoder_Estimates"] >= run.cycles)
                                   for a in axes.values()), "the drives read the run")
            states = {n: a.axis.state for n, a in axes.items()}
            torque_frames = {n: a.counts["Set_Input_Torque"] for n, a in axes.items()}
            rtr = {n: a.counts["rtr_Get_Encoder_Estimates"] for n, a in axes.items()}
        finally:
            bus.shutdown()
    last = {n: [s[n].q for s in run.samples if n in s][-20:] for n in nodes}
    assert abs(sum(last[0]) / len(last[0]) - 0.5) < 0.02
    assert abs(sum(last[3]) / len(last[3]) + 0.3) < 0.02
    first = next(s for s in run.samples if 0 in s)[0]
    assert abs(first.q) < 0.01 and first.enabled and first.fault is None
    assert states == {0: IDLE, 3: IDLE}
    for n in nodes:  # every cycle commanded, plus the bring-up's and the disarm's
        assert torque_frames[n] >= run.cycles + 2
        assert rtr[n] == (run.cycles if sampling == "rtr" else 0)


def test_frames_count_streamed_estimates_and_heartbeats():
    link = ODriveLink(can.Bus(interface="virtual", channel=new_channel()), (1, 2),
                      replace(link_config("streamed"), encoder_ms=1.0, heartbeat_ms=100.0))
    specs = link.frames()
    est = [f for f in specs if f.can_id == 1 << 5 | 0x09]
    assert [(f.dlc, f.rate_hz, f.per_cycle, f.rx) for f in est] == [(8, 1000.0, 0.0, True)]
    hb = [f for f in specs if f.can_id == 2 << 5 | 0x01]
    assert [(f.rate_hz, f.rx) for f in hb] == [(10.0, True)]
    cmd = [f for f in specs if f.can_id == 2 << 5 | 0x0E]
    assert [(f.per_cycle, f.rx) for f in cmd] == [(1.0, True)]  # another host's: a conflict
    # Set_Axis_State and Set_Controller_Mode: in the receive filters, no load of their own.
    mode = [f for f in specs if f.can_id in (2 << 5 | 0x07, 2 << 5 | 0x0B)]
    assert [(f.per_cycle, f.rate_hz, f.rx) for f in mode] == [(0.0, 0.0, True)] * 2
    rtr = ODriveLink(link.bus, (1,), link_config("rtr")).frames()
    assert sorted((f.dlc, f.per_cycle, f.rx) for f in rtr if f.can_id == 1 << 5 | 0x09) == \
           [(0, 1.0, False), (8, 1.0, True)]
    link.bus.shutdown()


def test_bring_up_names_a_silent_node():
    ch = new_channel()
    with odrives(ch, (0,), drive_config("streamed")) as axes:
        bus = can.Bus(interface="virtual", channel=ch)
        link = ODriveLink(bus, (0, 5), link_config("streamed"))
        try:
            # Node 0's heartbeat already queued here: node 5 is the only one silent, however
            # long the drive's thread stalls.
            sent = axes[0].counts["tx_Heartbeat"]
            wait_until(lambda: axes[0].counts["tx_Heartbeat"] > sent, "node 0's heartbeat")
            with pytest.raises(LinkError, match=r"node 5: no heartbeat within 0.3 s") as exc:
                link.arm(timeout=0.3)
        finally:
            bus.shutdown()
    assert (exc.value.node, exc.value.kind) == (5, "BringUp")


def test_bring_up_timeout_names_state_and_errors_of_a_drive_that_ignores_the_request():
    ch = new_channel()
    with odrives(ch, (2,), drive_config("streamed")) as axes:
        axes[2]._handlers["Set_Axis_State"] = lambda values: None
        bus = can.Bus(interface="virtual", channel=ch)
        link = ODriveLink(bus, (2,), link_config("streamed"))
        try:
            # A heartbeat already queued: the timeout is the state's, not a stalled thread's
            # first heartbeat's.
            sent = axes[2].counts["tx_Heartbeat"]
            wait_until(lambda: axes[2].counts["tx_Heartbeat"] > sent, "node 2's heartbeat")
            with pytest.raises(LinkError) as exc:
                link.arm(timeout=0.4)
        finally:
            bus.shutdown()
    assert exc.value.node == 2 and exc.value.kind == "BringUp"
    assert "not in CLOSED_LOOP_CONTROL within 0.4 s: state IDLE, axis error NONE" in str(exc.value)


def test_bring_up_fails_fast_on_an_axis_error_that_clear_errors_does_not_clear():
    ch = new_channel()
    with odrives(ch, (0,), drive_config("streamed")) as axes:
        axes[0]._handlers["Clear_Errors"] = lambda values: None  # a fault that persists
        axes[0].inject_error(DRV_FAULT)
        # Raised by the drive's thread before the bring-up's requests reach it.
        wait_until(lambda: axes[0].axis.axis_error != 0, "the injected error")
        bus = can.Bus(interface="virtual", channel=ch)
        link = ODriveLink(bus, (0,), link_config("streamed"))
        try:
            with pytest.raises(LinkError) as exc:
                link.arm(timeout=10.0)
        finally:
            bus.shutdown()
        refusals = axes[0].axis.refusals
    # The fail-fast message, not the timeout's ("not in CLOSED_LOOP_CONTROL within 10 s").
    assert exc.value.detail == ("axis error during bring-up: state IDLE, axis error DRV_FAULT, "
                                "procedure result DISARMED")
    assert refusals == 1


def refused_bring_up(drive: object, cfg: ODriveLinkConfig, timeout: float,
                     bus_of: Callable[[str], can.BusABC] | None = None,
                     after: Callable[[dict[int, ODriveAxis]], None] | None = None) -> LinkError:
    """Node 0's bring-up against a drive so configured (over ``bus_of(channel)``, a virtual
    bus by default): the BringUp refusal it must end in. ``after(axes)`` looks at the drive
    once the link has disarmed."""
    ch = new_channel()
    with odrives(ch, (0,), drive) as axes:
        bus = bus_of(ch) if bus_of else can.Bus(interface="virtual", channel=ch)
        link = ODriveLink(bus, (0,), cfg)
        try:
            with pytest.raises(LinkError) as exc:
                link.arm(timeout=timeout)
        finally:
            link.disarm()
            bus.shutdown()
        if after:
            after(axes)
    assert (exc.value.node, exc.value.kind) == (0, "BringUp") and not link.armed
    return exc.value


def test_bring_up_refuses_a_stream_slower_than_encoder_ms_naming_the_drive_setting():
    """ODrive's firmware streams estimates every 10 ms unless told otherwise: a loop set for
    1 ms would miss nine in ten and end in FeedbackLost. The bring-up measures the stream."""
    err = refused_bring_up(odrive_config(encoder_ms=10.0, heartbeat_ms=20.0),
                           replace(link_config("streamed"), encoder_ms=1.0), PATIENCE_S)
    m = re.fullmatch(r"Get_Encoder_Estimates every ([0-9.]+) ms \(median of 10\), but "
                     r"link.encoder_ms is 1: set the drive's axis.config.can.encoder_msg_rate_ms "
                     r"to it \(the firmware's default is 10\) or link.encoder_ms to the drive's",
                     err.detail)
    assert m, err.detail
    # The median of ten intervals: a few late ones on a loaded machine do not move it far.
    assert 9.0 <= float(m.group(1)) < 40.0


def test_bring_up_with_no_stream_names_the_setting_that_is_off():
    err = refused_bring_up(odrive_config(encoder_ms=0.0, heartbeat_ms=20.0),
                           link_config("streamed"), 1.0)
    assert re.fullmatch(
        r"only 0 Get_Encoder_Estimates in [0-9]+ ms after CLOSED_LOOP_CONTROL \(11 measure the "
        r"stream\): is the drive's axis.config.can.encoder_msg_rate_ms 0 \(off\)\? Set it to "
        r"link.encoder_ms \(2\) or use sampling: rtr", err.detail), err.detail


def test_a_slow_stream_gets_a_budget_of_its_own_past_a_short_bring_up_timeout():
    """300 ms estimates for a link set to 300 ms, with a 1 s bring-up: the 11 estimates need
    3 s, and the measurement takes them instead of blaming the drive."""
    ch = new_channel()
    with odrives(ch, (0,), odrive_config(encoder_ms=300.0, heartbeat_ms=20.0)):
        bus = can.Bus(interface="virtual", channel=ch)
        link = ODriveLink(bus, (0,), replace(link_config("streamed"), encoder_ms=300.0,
                                             heartbeat_timeout=HB_TIMEOUT_S))
        try:
            link.arm(timeout=1.0)
            armed = link.armed
        finally:
            link.disarm()
            bus.shutdown()
    assert armed


def test_a_stream_up_to_4x_slower_arms_and_the_wait_feeds_only_zero_torque():
    """5 ms estimates for a link set to 2 ms: let through (it costs samples, each held and
    counted). The measurement takes over 50 ms, so the watchdog is fed meanwhile: zero
    torque only, before the law's first command."""
    ch = new_channel()
    with odrives(ch, (0,), odrive_config(encoder_ms=5.0, heartbeat_ms=20.0)) as axes:
        spy = can.Bus(interface="virtual", channel=ch)
        bus = can.Bus(interface="virtual", channel=ch)
        link = ODriveLink(bus, (0,), link_config("streamed", heartbeat_timeout=HB_TIMEOUT_S))
        try:
            link.arm(timeout=PATIENCE_S)
            armed = link.armed
            torques = []
            while (m := spy.recv(timeout=0)) is not None:
                if m.arbitration_id == PROTO.frame_id("Set_Input_Torque", 0):
                    torques.append(PROTO["Set_Input_Torque"].decode(bytes(m.data))["Input_Torque"])
            state = axes[0].axis.state
        finally:
            link.disarm()
            bus.shutdown()
            spy.shutdown()
    assert armed and state == CLOSED_LOOP_CONTROL
    assert len(torques) >= 3 and set(torques) == {0.0}, torques  # the request, and feeds


class LosesOneFrame(can.BusABC):
    """A virtual bus whose send of one ID fails, as a full transmit queue (ENOBUFS) does."""

    def __init__(self, channel: str, lost_id: int) -> None:
        self.inner = can.Bus(interface="virtual", channel=channel)
        self.lost_id = lost_id
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == self.lost_id:
            raise can.CanOperationError("Transmit buffer full")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


def test_a_bring_up_frame_that_could_not_be_sent_stops_the_bring_up_before_arming():
    """CAN Simple acknowledges nothing: without Set_Controller_Mode the drive would arm in its
    boot mode, POSITION_CONTROL, holding its position against our torques."""
    seen = {}

    def after(axes: dict[int, ODriveAxis]) -> None:
        # The disarm's IDLE read by the drive: every frame sent is in by then.
        wait_until(lambda: axes[0].counts["Set_Axis_State"] >= 1, "the disarm's IDLE")
        seen.update(state=axes[0].axis.state, requests=axes[0].counts["Set_Axis_State"])

    err = refused_bring_up(drive_config("streamed"), link_config("streamed"), PATIENCE_S,
                           lambda ch: LosesOneFrame(ch, PROTO.frame_id("Set_Controller_Mode", 0)),
                           after)
    assert err.detail == "1 of the bring-up's frames could not be sent; not arming"
    assert seen == {"state": IDLE, "requests": 1}  # the disarm's IDLE only, never CLOSED_LOOP


@contextmanager
def _armed(ch: str, sampling: str, **drive: object) -> Iterator[tuple[ODriveLink, ODriveAxis]]:
    """One armed node 0 and its link."""
    with odrives(ch, (0,), drive_config(sampling, **drive)) as axes:
        bus = can.Bus(interface="virtual", channel=ch)
        link = ODriveLink(bus, (0,), link_config(sampling, heartbeat_timeout=HB_TIMEOUT_S))
        try:
            link.arm(timeout=3.0)
            yield link, axes[0]
        finally:
            link.disarm()
            bus.shutdown()


@pytest.mark.parametrize("sampling", MODES)
def test_heartbeat_lost_is_a_link_error_naming_the_node(sampling):
    with _armed(new_channel(), sampling) as (link, axis):
        pd_loop(link, 20, {0: 0.0})
        axis.silent.add("Heartbeat")
        with pytest.raises(LinkError) as exc:
            pd_loop(link, 10_000, {0: 0.0})
    assert (exc.value.node, exc.value.kind) == (0, "HeartbeatLost")
    # Judged on the age the link measured, not on this thread's clock: past the timeout.
    age_ms = float(re.fullmatch(rf"last heartbeat (\d+) ms ago \(timeout {HB_TIMEOUT_S:g} s\)",
                                exc.value.detail).group(1))
    assert age_ms >= link.cfg.heartbeat_timeout * 1e3  # the message rounds to the ms


@pytest.mark.parametrize("sampling", MODES)
def test_estimates_stopped_are_misses_and_they_resume(sampling):
    with _armed(new_channel(), sampling) as (link, axis):
        def sampled(run: Run) -> bool:
            return run.misses < run.cycles

        before = pd_loop(link, None, {0: 0.0}, until=sampled)
        axis.silent.add("Get_Encoder_Estimates")
        if sampling == "streamed":  # the drive's thread has seen the cut: no send in flight
            wait_until(lambda: axis.counts["withheld_Get_Encoder_Estimates"] >= 1,
                       "an estimate withheld")
        time.sleep(0.01)  # let the last streamed one be used or age out
        pd_loop(link, 1, {0: 0.0})
        during = pd_loop(link, 30, {0: 0.0})
        if sampling == "rtr":  # every request of the cut read by the drive before it ends
            wait_until(lambda: axis.counts["withheld_Get_Encoder_Estimates"] >= 31,
                       "the requests of the cut withheld")
        withheld = axis.counts["withheld_Get_Encoder_Estimates"]
        axis.silent.discard("Get_Encoder_Estimates")
        after = pd_loop(link, None, {0: 0.0}, until=sampled)
    # One estimate sent just as the stream was cut may still arrive (a stalled drive thread).
    assert during.cycles == 30 and during.misses >= 29
    assert before.misses < before.cycles and after.misses < after.cycles
    assert withheld >= (30 if sampling == "rtr" else 1)


@pytest.mark.parametrize("sampling", MODES)
def test_an_injected_axis_error_trips_the_fault_with_its_bits_named(sampling):
    with _armed(new_channel(), sampling) as (link, axis):
        pd_loop(link, 20, {0: 0.2})
        axis.inject_error(DRV_FAULT)
        run = pd_loop(link, None, {0: 0.2}, until=faulted)
        tripped = [s[0] for s in run.samples if 0 in s and s[0].fault]
        iq = axis.axis.iq_setpoint(0.0)
    assert tripped, "no sample carried the fault"
    kind, detail = tripped[0].fault
    assert kind == "DriveFault" and not tripped[0].enabled
    assert detail == "state IDLE, axis error DRV_FAULT, procedure result DISARMED"
    assert iq == 0.0


@pytest.mark.parametrize("sampling", MODES)
def test_estimates_already_queued_past_the_deadline_are_taken(sampling):
    """A host preempted past its window still reads the estimates that arrived in it (asked
    for by this cycle's RTR, or streamed since the cycle began): dropping them would count a
    miss the drive did not cause."""
    with _armed(new_channel(), sampling) as (link, axis):
        pd_loop(link, 20, {0: 0.0})
        for k in range(5):
            asked = axis.counts["rtr_Get_Encoder_Estimates"]
            sent = axis.counts["tx_Get_Encoder_Estimates"]
            link.start_cycle(k)
            deadline = time.monotonic() + 2.0
            while sampling == "rtr" and axis.counts["rtr_Get_Encoder_Estimates"] == asked:
                assert time.monotonic() < deadline, "the drive never heard the request"
                time.sleep(0.002)
            # An estimate sent since start_cycle: the RTR's answer, or the next streamed one.
            while axis.counts["tx_Get_Encoder_Estimates"] == sent:
                assert time.monotonic() < deadline, "the drive sent no estimate"
                time.sleep(0.002)
            time.sleep(0.005)  # from the drive's send to this bus's queue (virtual: at once)
            got = link.collect(time.monotonic() - 1.0)
            assert 0 in got and got[0].enabled and got[0].fault is None, k


# The drive's command watchdog in these tests: above this VM's stalls of the test's thread
# (over a second under load), so that only commands stopping for good let it expire.
WATCHDOG_S = 1.0


def test_watchdog_expiry_when_commands_stop_disarms_with_its_bit():
    with _armed(new_channel(), "streamed", enable_watchdog=True,
                watchdog_timeout=WATCHDOG_S) as (link, axis):
        armed = pd_loop(link, 50, {0: 0.1})
        starved = pd_loop(link, None, {0: 0.1}, command=False, until=faulted)
        faults = [s[0].fault for s in starved.samples if 0 in s and s[0].fault]
        disarm_reason = axis.axis.disarm_reason
    assert not any(s[0].fault for s in armed.samples if 0 in s)
    assert faults and "WATCHDOG_TIMER_EXPIRED" in faults[0][1]
    assert disarm_reason == WATCHDOG_TIMER_EXPIRED


def test_rtr_requests_feed_the_watchdog_as_the_firmware_does():
    """Every frame to the axis feeds it: in RTR mode a host that stops commanding but keeps
    requesting estimates is not caught by the drive (sarcd's own miss count must)."""
    with _armed(new_channel(), "rtr", enable_watchdog=True,
                watchdog_timeout=WATCHDOG_S) as (link, axis):
        # Requests only, for two and a half watchdog timeouts.
        t0 = time.monotonic()
        run = pd_loop(link, None, {0: 0.0}, command=False,
                      until=lambda r: time.monotonic() - t0 > 2.5 * WATCHDOG_S)
        state = axis.axis.state
    assert state == CLOSED_LOOP_CONTROL
    assert not any(s[0].fault for s in run.samples if 0 in s)


@pytest.mark.parametrize("sampling", MODES)
def test_estop_from_another_host_trips_the_fault(sampling):
    ch = new_channel()
    with _armed(ch, sampling) as (link, axis):
        pd_loop(link, 20, {0: 0.1})
        other = can.Bus(interface="virtual", channel=ch)
        other.send(can.Message(arbitration_id=PROTO.frame_id("Estop", 0), data=b"",
                               is_extended_id=False))
        run = pd_loop(link, None, {0: 0.1}, until=faulted)
        other.shutdown()
        faults = [s[0].fault for s in run.samples if 0 in s and s[0].fault]
    assert faults and "ESTOP_REQUESTED" in faults[0][1]
    assert axis.axis.disarm_reason == ESTOP_REQUESTED


def test_disarm_sends_zero_torque_then_idle_and_never_raises():
    ch = new_channel()
    with _armed(ch, "streamed") as (link, _axis):
        spy = can.Bus(interface="virtual", channel=ch)
        link.command(0, 10.0, True)
        link.disarm()
        time.sleep(0.02)
        sent = []
        while (m := spy.recv(timeout=0)) is not None:
            _node, cmd = PROTO.split(m.arbitration_id)
            name = PROTO.by_cmd[cmd].name
            if name in ("Set_Input_Torque", "Set_Axis_State"):
                sent.append((name, PROTO[name].decode(bytes(m.data))))
        spy.shutdown()
        link.bus.shutdown()
        link.disarm()  # on a dead bus: counted, not raised
    assert sent == [("Set_Input_Torque", {"Input_Torque": pytest.approx(0.4)}),
                    ("Set_Input_Torque", {"Input_Torque": 0.0}),
                    ("Set_Axis_State", {"Axis_Requested_State": IDLE})]
    assert link.send_errors >= 2


def test_a_non_finite_current_sends_zero_torque():
    """What goes on the bus is exactly 0 after 10 A, not the NaN (the emulated drive would
    take a NaN as 0 too, so the frame is what is judged)."""
    ch = new_channel()
    with _armed(ch, "streamed") as (link, _axis):
        spy = can.Bus(interface="virtual", channel=ch)
        link.command(0, 10.0, True)
        link.command(0, math.nan, True)
        torques = []
        deadline = time.monotonic() + 2.0
        while len(torques) < 2 and time.monotonic() < deadline:
            m = spy.recv(timeout=0.1)
            if m is not None and m.arbitration_id == PROTO.frame_id("Set_Input_Torque", 0):
                torques.append(PROTO["Set_Input_Torque"].decode(bytes(m.data))["Input_Torque"])
        spy.shutdown()
    assert torques == [pytest.approx(0.4), 0.0]


@pytest.mark.parametrize("name,values", [
    ("Set_Input_Torque", {"Input_Torque": 0.1}),
    ("Set_Axis_State", {"Axis_Requested_State": IDLE}),
    ("Set_Controller_Mode", {"Control_Mode": 2, "Input_Mode": 1}),
    ("Set_Input_Pos", {"Input_Pos": 1.0, "Vel_FF": 0.0, "Torque_FF": 0.0}),
    ("Set_Input_Vel", {"Input_Vel": 1.0, "Input_Torque_FF": 0.0})])
def test_another_hosts_control_frame_on_our_node_is_a_conflict(name, values):
    ch = new_channel()
    with _armed(ch, "streamed") as (link, _axis):
        pd_loop(link, 20, {0: 0.0})
        other = can.Bus(interface="virtual", channel=ch)
        other.send(can.Message(arbitration_id=PROTO.frame_id(name, 0),
                               data=PROTO[name].encode(values), is_extended_id=False))
        with pytest.raises(LinkError) as exc:
            pd_loop(link, 500, {0: 0.0})
        other.shutdown()
    assert (exc.value.node, exc.value.kind) == (0, "ControllerConflict")
    assert exc.value.detail == f"{name} from another host on node 0"


class Timeline(timeline.Timeline):
    def arrive(self, t: float, name: str, node: int = 0, **values: float) -> None:
        self.put(t, PROTO.frame_id(name, node), PROTO[name].encode(values))


def estimate(pos: float, vel: float = 0.0) -> dict[str, float]:
    return {"Pos_Estimate": pos, "Vel_Estimate": vel}


@contextmanager
def timeline_link(sampling: str, nodes: tuple[int, ...] = (0,)
                  ) -> Iterator[tuple[ODriveLink, Timeline]]:
    bus = Timeline()
    try:
        yield ODriveLink(bus, nodes, link_config(sampling), clock=bus.clock,
                         wall=lambda: bus.t, stamps=True), bus
    finally:
        bus.shutdown()


def test_an_rtr_answer_that_comes_after_its_deadline_is_no_later_cycles_sample():
    """Cycle 1's answer arrives after cycle 1's window: cycle 2 must not take it for its own
    (a sample a period old, the case the native link's counter echo guards), but takes its
    own answer, which comes after its request."""
    with timeline_link("rtr") as (link, bus):
        bus.t = 1.0
        link.start_cycle(1)
        bus.arrive(1.0035, "Get_Encoder_Estimates", **estimate(1.0))  # cycle 1's, late
        assert link.collect(1.003) == {}
        bus.t = 1.004
        link.start_cycle(2)
        bus.arrive(1.0045, "Get_Encoder_Estimates", **estimate(2.0))  # cycle 2's own
        got = link.collect(1.007)
        assert got[0].q == pytest.approx(2.0 * 2 * math.pi)
        assert got[0].t_rx >= 1.0045


def test_an_rtr_answer_queued_before_the_request_is_not_taken():
    with timeline_link("rtr") as (link, bus):
        bus.arrive(0.5, "Get_Encoder_Estimates", **estimate(1.0))
        bus.t = 1.0
        link.start_cycle(1)
        assert link.collect(1.003) == {}  # nothing came after the request


HEARTBEAT = {"Axis_Error": 0, "Axis_State": 8, "Procedure_Result": 0,
             "Trajectory_Done_Flag": 0}


def test_an_estimate_queued_through_a_stall_is_as_old_as_its_stamp():
    """The drive fell silent at 1.0 s and this process stalled until 1.3 s: the estimate read
    at 1.3 s arrived at 1.0 s, and is no cycle's sample (stamped at its reading, it passed
    for fresh)."""
    with timeline_link("streamed") as (link, bus):
        bus.arrive(1.0, "Get_Encoder_Estimates", **estimate(1.0))
        bus.t = 1.3
        link.start_cycle(1)
        assert link.collect(1.303) == {}
        assert link.state[0].est[2] == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("heard_at, last", [
    (0.7, "603 ms ago"),  # queued through a stall: judged by its stamp, not its reading
    (None, "never")])
def test_an_armed_drive_whose_heartbeat_is_stale_or_never_came_is_heartbeat_lost(heard_at,
                                                                                  last):
    with timeline_link("streamed") as (link, bus):
        link.armed = True
        if heard_at is not None:
            bus.arrive(heard_at, "Heartbeat", **HEARTBEAT)
        bus.t = 1.3
        link.start_cycle(1)
        with pytest.raises(LinkError) as err:
            link.collect(1.303)
    assert (err.value.node, err.value.kind, err.value.detail) == (
        0, "HeartbeatLost", f"last heartbeat {last} (timeout 0.5 s)")


def test_a_stamp_not_to_be_believed_gives_way_to_the_time_of_reading():
    """From the future (the wall clock stepped back) or older than STAMP_MAX_AGE_S (a bus
    whose messages carry no stamp): the time of reading stands in."""
    with timeline_link("streamed") as (link, bus):
        for stamp in (5.0, -100.0):
            bus.arrivals.append((1.0, can.Message(
                arbitration_id=PROTO.frame_id("Get_Encoder_Estimates", 0), timestamp=stamp,
                data=PROTO["Get_Encoder_Estimates"].encode(estimate(1.0)),
                is_extended_id=False)))
            bus.t = 1.0
            link.start_cycle(1)
            assert link.state[0].est[2] == pytest.approx(1.0, abs=1e-5)


def test_stamps_are_believed_only_from_buses_that_stamp_with_time_time():
    """SocketCAN and udp_multicast (the kernel's receive time), virtual (the send time); an
    adapter's own clock (kvaser, pcan) drifts from time.time(), and a few ms of it would make
    every 1 ms stream look stale: there the time of reading stands in."""
    from sarcd.host.bus import DropOwnEchoes
    from sarcd.link.odrive import stamps_believed

    virtual = can.Bus(interface="virtual", channel=new_channel())
    wrapped = DropOwnEchoes(can.Bus(interface="virtual", channel=new_channel()))
    try:
        assert stamps_believed(virtual) and stamps_believed(wrapped)
        with timeline_link("streamed") as (_link, bus):
            assert not stamps_believed(bus)
            late = ODriveLink(bus, (0,), link_config("streamed"), clock=bus.clock,
                              wall=lambda: bus.t)
            bus.arrive(1.0, "Get_Encoder_Estimates", **estimate(1.0))
            bus.t = 1.3
            late.start_cycle(1)
            assert late.state[0].est[2] == pytest.approx(1.3, abs=1e-5)  # read time
    finally:
        virtual.shutdown()
        wrapped.shutdown()


def test_a_streamed_estimate_is_used_once():
    """No new estimate since the last cycle's: a miss, not the same sample again."""
    with timeline_link("streamed") as (link, bus):
        bus.arrive(1.0005, "Get_Encoder_Estimates", **estimate(1.0))
        bus.t = 1.001
        link.start_cycle(1)
        assert link.collect(1.003)[0].q == pytest.approx(2 * math.pi)
        bus.t = 1.0015  # within the 2 ms stream period of it: young enough, but already used
        link.start_cycle(2)
        assert link.collect(1.0018) == {}
        bus.arrive(1.0019, "Get_Encoder_Estimates", **estimate(1.5))
        bus.t = 1.002
        link.start_cycle(3)
        assert link.collect(1.003)[0].q == pytest.approx(1.5 * 2 * math.pi)


@pytest.mark.parametrize("dbc", ["ours", "odrive"])
def test_a_candump_capture_of_a_session_decodes_with_cantools(dbc, tmp_path):
    ch = new_channel()
    spy = can.Bus(interface="virtual", channel=ch)
    with _armed(ch, "rtr") as (link, _axis):
        pd_loop(link, 20, {0: 0.1})
    lines = []
    while (m := spy.recv(timeout=0)) is not None:
        lines.append(format_line(m, "vcan0"))
    spy.shutdown()
    if dbc == "ours":
        path, prefix = str(DBC_PATH), ""
    else:
        utils = pytest.importorskip("odrive_can.utils", reason="odrive-can needs Python >= 3.11")
        path, prefix = str(utils.get_dbc_path()), "Axis0_"
    p = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", path],
                       input="\n".join(lines) + "\n", capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert f"{prefix}Heartbeat(Axis_" in out or f"{prefix}Heartbeat(Trajectory" in out
    assert "Axis_State: CLOSED_LOOP_CONTROL" in out
    assert "Control_Mode: TORQUE_CONTROL" in out and "Input_Mode: PASSTHROUGH" in out
    assert f"{prefix}Get_Encoder_Estimates(" in out and f"{prefix}Set_Input_Torque(" in out
    assert "Axis_Requested_State: IDLE" in out  # the disarm


def test_a_collect_long_after_its_start_cycle_takes_the_newest_estimate():
    """Pipelined (loop.pipelined), a whole sleep lies between start_cycle and collect: the
    estimate start_cycle read is a period old by then, and one that came during the sleep
    must be the one used."""
    ch = new_channel()
    with _armed(ch, "streamed") as (link, axis):
        pd_loop(link, 20, {0: 0.0})
        axis.silent.add("Get_Encoder_Estimates")  # from here on, the estimates are ours
        other = can.Bus(interface="virtual", channel=ch)
        try:
            def estimate(turns: float) -> None:
                data = PROTO["Get_Encoder_Estimates"].encode(
                    {"Pos_Estimate": turns, "Vel_Estimate": 0.0})
                other.send(can.Message(arbitration_id=PROTO.frame_id("Get_Encoder_Estimates",
                                                                      0),
                                       data=data, is_extended_id=False))
            # The drive's thread has seen the cut (its next estimate withheld): a send it
            # had begun has landed, and none of its own comes after ours.
            wait_until(lambda: axis.counts["withheld_Get_Encoder_Estimates"] >= 1,
                       "an estimate withheld")
            link.collect(time.monotonic())  # whatever the drive streamed last, used up
            estimate(0.25)
            link.start_cycle(1)  # reads it: the newest when the cycle was asked for
            estimate(0.5)  # during the sleep
            got = link.collect(time.monotonic())
        finally:
            other.shutdown()
    assert got[0].q == pytest.approx(0.5 * 2 * math.pi)


def test_float32_steps_and_where_they_pass_a_count() -> None:
    assert [float32_step(x) for x in (1.0, 1000.0, -1024.0, 3000.0)] == \
        [2.0**-23, 2.0**-14, 2.0**-13, 2.0**-12]
    assert coarser_than_a_count(16384) == 1024.0  # 512..1024: the step is one count, exactly
    assert float32_step(1023.9) * 16384 == 1.0 and float32_step(1024.0) * 16384 == 2.0
    assert coarser_than_a_count(2000) == 8192.0  # not a power of two: 0.98 counts below
    assert float32_step(8191.0) * 2000 < 1.0 < float32_step(8192.0) * 2000


@pytest.mark.parametrize(("offset", "warnings"), [(0.0, []), (999.0, []),
                                                   (3000.0, ["4 counts of 16384"])])
def test_an_odrive_far_from_zero_is_warned_of_its_coarse_position(offset, warnings, caplog):
    """At 3000 turns a float32 steps by 2^-12 turns, 4 counts: the position sarcd reads is
    quantised that coarsely, once warned of, however many samples follow."""
    ch = new_channel()
    with odrives(ch, (0,), drive_config("streamed", position_offset=offset)):
        bus = can.Bus(interface="virtual", channel=ch)
        link = ODriveLink(bus, (0,), link_config("streamed", heartbeat_timeout=HB_TIMEOUT_S),
                          counts_per_rev={0: 16384})
        try:
            link.arm(timeout=3.0)
            with caplog.at_level("WARNING", logger="sarcd.link.odrive"):
                run = pd_loop(link, None, {0: offset * 2 * math.pi}, command=False,
                              until=lambda r: sum(0 in s for s in r.samples) >= 50)
        finally:
            link.disarm()
            bus.shutdown()
    got = [r.getMessage() for r in caplog.records if "float32" in r.getMessage()]
    assert len(got) == len(warnings)
    for text, want in zip(got, warnings, strict=True):
        assert want in text and f"node 0: at {offset:.0f} turns" in text
    # The motor stands (no torque commanded): its position, to the float32 step and the
    # encoder's count (the emulator reports the count's centre).
    tolerance = (float32_step(offset) + 1 / 16384) * 2 * math.pi
    q = [s[0].q for s in run.samples if 0 in s]
    assert q and all(abs(x - offset * 2 * math.pi) <= tolerance for x in q)


@pytest.mark.parametrize(("state", "error", "why"), [
    (IDLE, 0, "state IDLE, axis error NONE, procedure result SUCCESS"),
    (CLOSED_LOOP_CONTROL, DRV_FAULT,
     "state CLOSED_LOOP_CONTROL, axis error DRV_FAULT, procedure result SUCCESS"),
])
def test_an_armed_drive_out_of_closed_loop_or_with_an_error_is_a_fault(state, error, why):
    """Enabled is closed loop and no error, both: an ODrive that fell to IDLE with no error
    (another host's Set_Axis_State, a button) or one that reports an error it still runs
    through is no drive to command."""
    with timeline_link("streamed") as (link, bus):
        link.armed = True
        for t, hb in ((0.9995, HEARTBEAT), (1.0005, {**HEARTBEAT, "Axis_State": state,
                                                     "Axis_Error": error})):
            bus.arrive(t - 0.0004, "Get_Encoder_Estimates", **estimate(1.0))
            bus.arrive(t, "Heartbeat", **hb)
            bus.t = t + 0.0005
            link.start_cycle(1)
            got = link.collect(bus.t + 0.002)[0]
            if hb is HEARTBEAT:
                assert got.enabled and got.fault is None  # the same drive, healthy
    assert not got.enabled and got.fault == ("DriveFault", why)


def test_the_estimates_are_turns_and_turns_per_second_in_rad():
    with timeline_link("streamed") as (link, bus):
        bus.arrive(1.0005, "Get_Encoder_Estimates", **estimate(-1.25, 0.5))
        bus.t = 1.001
        link.start_cycle(1)
        got = link.collect(1.003)[0]
    assert (got.q, got.qdot) == (-1.25 * 2 * math.pi, 0.5 * 2 * math.pi)


def test_every_node_answering_within_the_window_is_collected_however_late_in_it():
    with timeline_link("streamed", nodes=(0, 1)) as (link, bus):
        bus.t = 1.0
        link.start_cycle(1)
        bus.arrive(1.0002, "Get_Encoder_Estimates", 0, **estimate(1.0))
        bus.arrive(1.0029, "Get_Encoder_Estimates", 1, **estimate(2.0))  # 0.1 ms to spare
        got = link.collect(1.003)
    assert sorted(got) == [0, 1] and got[1].q == pytest.approx(2.0 * 2 * math.pi)


def test_a_silent_drive_gives_no_sample_and_the_collect_ends_at_its_deadline():
    with timeline_link("rtr") as (link, bus):
        bus.t = 1.0
        link.start_cycle(1)
        assert link.collect(1.003) == {}
        assert 1.003 <= bus.t < 1.0031  # waited the window on the link's clock, no longer


def test_the_rtr_request_is_the_dbc_frame_with_its_length():
    """The firmware answers a remote frame of Get_Encoder_Estimates's ID; its DLC is the
    message's (8), as the DBC and a CAN analyser expect of it."""
    with timeline_link("rtr") as (link, bus):
        link.start_cycle(1)
        (req,) = bus.sent
    assert (req.arbitration_id, req.is_remote_frame, req.dlc, req.is_extended_id) == (
        PROTO.frame_id("Get_Encoder_Estimates", 0), True, 8, False)


def test_a_position_at_exactly_the_coarse_power_of_two_is_warned(caplog):
    with timeline_link("streamed") as (link, bus):
        link.counts_per_rev[0] = 16384
        link.state[0].coarse_at = coarser_than_a_count(16384)
        bus.arrive(1.0005, "Get_Encoder_Estimates", **estimate(1024.0))
        bus.t = 1.001
        with caplog.at_level("WARNING", logger="sarcd.link.odrive"):
            link.start_cycle(1)
            link.collect(1.003)
    assert [r.getMessage() for r in caplog.records] == [
        "node 0: at 1024 turns the ODrive's float32 position steps by 0.000122 turns, "
        "2 counts of 16384 a turn (0.00077 rad): set its position nearer zero "
        "(Set_Absolute_Position) to have the encoder's resolution back"]
    assert link.state[0].coarse_at == 2048.0


def test_a_disarm_that_fails_counts_each_frame_after_earlier_errors_and_goes_on(caplog):
    """The daemon sends the disarm again while its send-error count moves: a failure must
    move it from wherever earlier ones left it, and one frame's failure must not stop the
    next (a bus driver's fault of another type than python-can's CanError)."""
    with timeline_link("streamed") as (link, bus):
        link.send_errors = 3
        tried: list[int] = []

        def broken(msg: can.Message, timeout: float | None = None) -> None:
            tried.append(msg.arbitration_id)
            raise OSError(105, "No buffer space available")

        bus.send = broken
        with caplog.at_level("ERROR", logger="sarcd.link.odrive"):
            link.disarm()
    assert tried == [PROTO.frame_id("Set_Input_Torque", 0), PROTO.frame_id("Set_Axis_State", 0)]
    assert link.send_errors == 5 and not link.armed
    assert [r.getMessage() for r in caplog.records] == [
        "node 0: Set_Input_Torque on disarm failed", "node 0: Set_Axis_State on disarm failed"]


def test_frames_that_are_no_reading_are_counted_and_give_no_sample():
    """A short frame, a non-finite position or velocity, and frames of the estimate's ID that
    are not it (a remote frame, an extended ID, an error frame) are never a sample; the
    heartbeats that are read are counted."""
    est_id = PROTO.frame_id("Get_Encoder_Estimates", 0)
    good = PROTO["Get_Encoder_Estimates"].encode(estimate(1.0))
    with timeline_link("streamed") as (link, bus):
        for t, msg in enumerate((
                can.Message(arbitration_id=PROTO.frame_id("Heartbeat", 0),
                            data=PROTO["Heartbeat"].encode(HEARTBEAT)[:7],
                            is_extended_id=False),
                can.Message(arbitration_id=est_id, data=good[:7], is_extended_id=False),
                can.Message(arbitration_id=est_id, is_remote_frame=True, dlc=8,
                            is_extended_id=False),
                can.Message(arbitration_id=est_id, data=good, is_extended_id=True),
                can.Message(arbitration_id=est_id, data=good, is_error_frame=True,
                            is_extended_id=False))):
            msg.timestamp = 1.0 + t * 1e-4
            bus.arrivals.append((msg.timestamp, msg))
        for t, bad in ((1.0006, estimate(1.0, math.nan)), (1.0007, estimate(math.inf, 0.0))):
            bus.arrive(t, "Get_Encoder_Estimates", **bad)
        for t in (1.0008, 1.0009):
            bus.arrive(t, "Heartbeat", **HEARTBEAT)
        bus.t = 1.001
        link.start_cycle(1)
        assert link.collect(1.003) == {}
    assert dict(link.bad_frames) == {"wrong_length": 2, "non_finite": 2}
    assert link.heartbeats == 2 and link.state[0].hb_count == 2 and link.state[0].est is None


def test_a_receive_that_fails_is_a_bus_error_with_the_drivers_words():
    """An interface taken down under the loop (`ip link set can0 down`): python-can raises,
    and the cycle ends in the daemon's BusError fault, not in a stack trace."""
    with timeline_link("streamed") as (link, bus):
        def down(timeout: float | None = None) -> can.Message | None:
            raise can.CanOperationError("Network is down")

        bus.recv = down
        with pytest.raises(LinkError) as err:
            link.start_cycle(1)
    assert (err.value.node, err.value.kind, err.value.detail) == (
        None, "BusError", "Network is down")
