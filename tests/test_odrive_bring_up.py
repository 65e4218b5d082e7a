"""The ODrive link's bring-up (``arm``) against a scripted drive on the scripted bus: each
heartbeat and estimate arrives at a set time on the link's own clock, and the drive answers
what the link sends (Clear_Errors, Set_Axis_State), so what the bring-up waits for, sends,
measures and refuses is judged exactly, with no thread (tests/test_odrive_link.py runs the
same bring-up against the emulated ODrive)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import can
import pytest

from drive_emulator.odrive_state import CLOSED_LOOP_CONTROL, DRV_FAULT, IDLE
from sarcd.frames.odrive import odrive_protocol
from sarcd.link.base import LinkError
from sarcd.link.odrive import ODriveLink, ODriveLinkConfig
from tests.timeline import Timeline

PROTO = odrive_protocol()
# The drive takes this long from Set_Axis_State to closed loop: longer than any one receive
# of the bring-up looks ahead (10 ms), so what the drive says is never decided before it hears.
CLOSING_S = 0.02


@dataclass
class Script:
    """One scripted ODrive: heartbeats every ``hb_s`` from ``hb_at``, estimates every
    ``est_s`` (None: no stream) from ``est_at`` until ``est_until``; ``error`` shown until
    Clear_Errors (never, if ``sticky``), and for ``clear_lag_s`` after it (a heartbeat already
    on its way); ``closes``: it obeys Set_Axis_State CLOSED_LOOP_CONTROL."""

    hb_at: float | None = 0.05
    hb_s: float = 0.1
    est_s: float | None = 0.001
    est_at: float = 0.0005
    est_until: float = math.inf
    state: int = IDLE
    error: int = 0
    sticky: bool = False
    clear_lag_s: float = 0.0
    closes: bool = True
    requested: float | None = None
    cleared: float | None = None


class ScriptedODrives(Timeline):
    def __init__(self, scripts: dict[int, Script]) -> None:
        super().__init__()
        self.scripts = scripts
        self.sent_at: list[float] = []
        self.refuse: set[str] = set()  # frame names whose send fails (a full queue)
        self._next = {n: [s.hb_at, s.est_at] for n, s in scripts.items()}

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        node, cmd = PROTO.split(msg.arbitration_id)
        name = PROTO.by_cmd[cmd].name
        if name in self.refuse:
            raise can.CanOperationError("Transmit buffer full")
        super().send(msg)
        self.sent_at.append(self.t)
        s = self.scripts.get(node)
        if s is None:
            return
        if name == "Clear_Errors" and s.cleared is None:
            s.cleared = self.t
        elif name == "Set_Axis_State" and s.closes and PROTO[name].decode(
                bytes(msg.data))["Axis_Requested_State"] == CLOSED_LOOP_CONTROL:
            s.requested = self.t

    def recv(self, timeout: float | None = None) -> can.Message | None:
        assert timeout is not None, "a receive with no timeout"
        self._produce(self.t + timeout)
        return super().recv(timeout)

    def _produce(self, limit: float) -> None:
        for n, s in self.scripts.items():
            hb, est = self._next[n]
            while hb is not None and hb <= limit:
                state = CLOSED_LOOP_CONTROL if s.requested is not None and \
                    hb >= s.requested + CLOSING_S else s.state
                error = s.error if s.sticky or s.cleared is None or \
                    hb < s.cleared + s.clear_lag_s else 0
                self.put(hb, PROTO.frame_id("Heartbeat", n), PROTO["Heartbeat"].encode({
                    "Axis_Error": error, "Axis_State": state, "Procedure_Result": 0,
                    "Trajectory_Done_Flag": 0}))
                hb += s.hb_s
            while s.est_s is not None and est <= min(limit, s.est_until):
                self.put(est, PROTO.frame_id("Get_Encoder_Estimates", n),
                         PROTO["Get_Encoder_Estimates"].encode({"Pos_Estimate": 0.25,
                                                                "Vel_Estimate": 0.0}))
                est += s.est_s
            self._next[n] = [hb, est]

    def names(self) -> list[tuple[int, str, dict[str, float]]]:
        """What the link sent, decoded: (node, message, values)."""
        out = []
        for msg in self.sent:
            node, cmd = PROTO.split(msg.arbitration_id)
            name = PROTO.by_cmd[cmd].name
            out.append((node, name, dict(PROTO[name].decode(bytes(msg.data)))))
        return out


@contextmanager
def bring_up(scripts: dict[int, Script], **cfg: float | str
             ) -> Iterator[tuple[ODriveLink, ScriptedODrives]]:
    bus = ScriptedODrives(scripts)
    link = ODriveLink(bus, tuple(scripts), ODriveLinkConfig(**cfg), clock=bus.clock,
                      wall=lambda: bus.t, stamps=True)
    try:
        yield link, bus
    finally:
        bus.shutdown()



def feeds(bus: ScriptedODrives) -> list[float]:
    """When each round of zero-torque feeds went out, after the bring-up's own frames."""
    rounds = sorted({t for t, (_, name, _) in zip(bus.sent_at, bus.names(), strict=True)
                     if name == "Set_Input_Torque"})
    return rounds[1:]  # the first is the bring-up's own zero


def test_the_bring_up_hears_every_node_then_sends_its_frames_and_feeds_only_zero(caplog):
    with bring_up({0: Script(), 1: Script(hb_at=0.07)}) as (link, bus):
        with caplog.at_level("INFO", logger="sarcd.link.odrive"):
            link.arm(1.0)
        sent = bus.names()
    assert link.armed and 0.17 < bus.t < 0.19  # node 1's first closed-loop heartbeat, +11 ms
    assert sent[:8] == [(n, name, values) for n in (0, 1) for name, values in (
        ("Clear_Errors", {"Identify": 0}),
        ("Set_Controller_Mode", {"Control_Mode": 1, "Input_Mode": 1}),  # torque, passthrough
        ("Set_Input_Torque", {"Input_Torque": 0.0}),
        ("Set_Axis_State", {"Axis_Requested_State": CLOSED_LOOP_CONTROL}))]
    assert bus.sent_at[0] >= 0.07  # not before node 1 was heard
    # Then the watchdog's feeds, to both nodes, zero torque, each round 20 ms after the last.
    assert sent[8:] == [(n, "Set_Input_Torque", {"Input_Torque": 0.0})
                        for _ in range(5) for n in (0, 1)]
    rounds = [bus.sent_at[0], *feeds(bus)]
    assert all(0.02 <= b - a < 0.0201 for a, b in itertools.pairwise(rounds)), rounds
    assert [r.getMessage() for r in caplog.records] == [
        "node 0: estimates every 1.00 ms (median)", "node 1: estimates every 1.00 ms (median)",
        "ODrive nodes 0, 1 armed (TORQUE_CONTROL, PASSTHROUGH, streamed sampling)"]


def test_a_closed_loop_heartbeat_from_before_the_request_does_not_arm():
    """Left in closed loop by an earlier run: only a heartbeat after the request tells the
    drive heard it (and took the new controller mode)."""
    with bring_up({0: Script(state=CLOSED_LOOP_CONTROL)}) as (link, bus):
        link.arm(1.0)
    assert link.armed and 0.15 < bus.t < 0.17


@pytest.mark.parametrize(("silent", "detail"), [
    ((5,), "no heartbeat within 0.3 s (silent nodes: 5)"),
    ((0, 5), "no heartbeat within 0.3 s (silent nodes: 0, 5)")])
def test_a_node_never_heard_is_named_at_the_deadline_and_nothing_is_sent(silent, detail):
    scripts = {n: Script(hb_at=None if n in silent else 0.05) for n in (0, 5)}
    with bring_up(scripts) as (link, bus), pytest.raises(LinkError) as err:
        link.arm(0.3)
    assert (err.value.node, err.value.kind, err.value.detail) == (silent[0], "BringUp", detail)
    assert 0.3 <= bus.t < 0.30001 and bus.sent == [] and not link.armed


def test_a_drive_that_ignores_the_request_times_out_naming_its_state_and_is_fed_meanwhile():
    with bring_up({0: Script(closes=False)}) as (link, bus), pytest.raises(LinkError) as err:
        link.arm(0.4)
    assert (err.value.node, err.value.kind, err.value.detail) == (
        0, "BringUp", "not in CLOSED_LOOP_CONTROL within 0.4 s: state IDLE, axis error NONE, "
                      "procedure result SUCCESS")
    assert 0.4 <= bus.t < 0.4001 and not link.armed
    assert len(feeds(bus)) == 17  # 0.07, 0.09 .. 0.39: every 20 ms to the end


def test_an_axis_error_that_clear_errors_leaves_fails_at_the_second_heartbeat_after_it():
    """One heartbeat may have left the drive before Clear_Errors reached it; the second one
    after the request still showing the error is the error's, not the wire's."""
    script = Script(error=DRV_FAULT, sticky=True, closes=False)
    with bring_up({0: script}) as (link, bus), pytest.raises(LinkError) as err:
        link.arm(10.0)
    assert (err.value.node, err.value.kind, err.value.detail) == (
        0, "BringUp", "axis error during bring-up: state IDLE, axis error DRV_FAULT, "
                      "procedure result SUCCESS")
    assert 0.25 <= bus.t < 0.251  # heartbeats at 0.05 (before), 0.15 (first after), 0.25


def test_an_error_still_shown_by_the_first_heartbeat_after_clear_errors_is_no_refusal():
    with bring_up({0: Script(error=DRV_FAULT, clear_lag_s=0.15)}) as (link, bus):
        link.arm(1.0)
    assert link.armed and 0.25 < bus.t < 0.27  # the 0.15 heartbeat still had it


@pytest.mark.parametrize(("refused", "lost"), [({"Set_Controller_Mode"}, 1),
                                               ({"Clear_Errors", "Set_Input_Torque"}, 2)])
def test_a_bring_up_frame_not_sent_stops_before_the_closed_loop_request(refused, lost):
    """CAN Simple acknowledges nothing: armed without its Set_Controller_Mode, the drive
    would hold its position against our torques (its boot mode, POSITION_CONTROL)."""
    with bring_up({0: Script()}) as (link, bus):
        bus.refuse = refused
        link.send_errors = 3  # earlier failures are not this bring-up's
        with pytest.raises(LinkError) as err:
            link.arm(1.0)
        sent = [name for _, name, _ in bus.names()]
    assert (err.value.node, err.value.kind, err.value.detail) == (
        0, "BringUp", f"{lost} of the bring-up's frames could not be sent; not arming")
    assert "Set_Axis_State" not in sent and link.send_errors == 3 + lost


# 20.04 ms: ten intervals fit the 224 ms budget, and 0.1 % off the figure would show as 20.1.
@pytest.mark.parametrize(("est_ms", "armed"),
                         [(3.9, True), (4.1, False), (5.0, False), (20.04, False)])
def test_the_stream_is_measured_and_one_over_4x_slower_than_encoder_ms_refused(est_ms, armed):
    with bring_up({0: Script(est_s=est_ms * 1e-3)}) as (link, _bus):
        if armed:
            link.arm(1.0)
        else:
            with pytest.raises(LinkError) as err:
                link.arm(1.0)
    assert link.armed == armed
    if not armed:
        assert (err.value.node, err.value.kind, err.value.detail) == (
            0, "BringUp", f"Get_Encoder_Estimates every {est_ms:.1f} ms (median of 10), but "
            "link.encoder_ms is 1: set the drive's axis.config.can.encoder_msg_rate_ms to it "
            "(the firmware's default is 10) or link.encoder_ms to the drive's")


@pytest.mark.parametrize(("until", "encoder_ms", "detail"), [
    (math.inf, 1.0, None),
    # Stopped before closed loop: what came before it proves nothing of the stream.
    (0.149, 1.0, "only 0 Get_Encoder_Estimates in 224 ms after CLOSED_LOOP_CONTROL (11 measure "
                 "the stream): is the drive's axis.config.can.encoder_msg_rate_ms 0 (off)? Set "
                 "it to link.encoder_ms (1) or use sampling: rtr"),
    (0.1535, 1.0, "only 3 Get_Encoder_Estimates in 224 ms after CLOSED_LOOP_CONTROL (11 measure "
                  "the stream): slower than link.encoder_ms says: set the drive's "
                  "axis.config.can.encoder_msg_rate_ms to link.encoder_ms (1) or use sampling: "
                  "rtr"),
    # The budget's share of encoder_ms: 0.2 s + 24 x 100 ms.
    (0.149, 100.0, "only 0 Get_Encoder_Estimates in 2600 ms after CLOSED_LOOP_CONTROL (11 "
                   "measure the stream): is the drive's axis.config.can.encoder_msg_rate_ms 0 "
                   "(off)? Set it to link.encoder_ms (100) or use sampling: rtr")])
def test_a_stream_that_stops_is_refused_with_its_count_in_a_budget_of_its_own(until,
                                                                              encoder_ms, detail):
    """A 0.2 s bring-up closes the loop at 0.15 s; the measurement still has its own time
    (0.2 s + twice 12 intervals of encoder_ms: 224 ms at 1 ms), past the bring-up's deadline."""
    with bring_up({0: Script(est_until=until)}, encoder_ms=encoder_ms) as (link, _bus):
        try:
            link.arm(0.2)
            got = None
        except LinkError as exc:
            got = (exc.node, exc.kind, exc.detail)
    assert (got, link.armed) == (detail and (0, "BringUp", detail), detail is None)


def test_a_slow_stream_gets_the_time_it_needs_and_the_watchdog_is_fed_through_it(caplog):
    """100 ms estimates for a link set to 100 ms: the 11 that measure it need a second, far
    past a 0.2 s bring-up's deadline, and the feeds go on until they are in."""
    with bring_up({0: Script(est_s=0.1, est_at=0.155)}, encoder_ms=100.0) as (link, bus), \
            caplog.at_level("INFO", logger="sarcd.link.odrive"):
        link.arm(0.2)
    assert link.armed and 1.15 < bus.t < 1.16
    rounds = feeds(bus)
    assert rounds[-1] > 1.13 and all(b - a < 0.0201 for a, b in itertools.pairwise(rounds))
    assert caplog.records[0].getMessage() == "node 0: estimates every 100.00 ms (median)"


def test_rtr_sampling_arms_on_the_closed_loop_heartbeat_with_no_stream():
    with bring_up({0: Script(est_s=None)}, sampling="rtr") as (link, bus):
        link.arm(1.0)
    assert link.armed and 0.15 < bus.t < 0.151
