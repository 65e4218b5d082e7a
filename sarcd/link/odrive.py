"""The ``odrive`` profile: sarcd's link to ODrives over CAN Simple (firmware 0.6), in torque mode.

There is no Sync and no counter echo. A host samples an ODrive one of two ways, both here:

- ``streamed``: each drive sends Get_Encoder_Estimates every ``encoder_ms`` on its own clock;
  a cycle takes the newest estimate not yet used, if it arrived no earlier than one stream
  period before the cycle started (so a loop locked to the stream gets every one, and a stale
  one is never reused); the bring-up times the stream and refuses one much slower than
  ``encoder_ms`` (the firmware's default is 10 ms);
- ``rtr``: each cycle sends an RTR on Get_Encoder_Estimates per node; only an answer received
  after the cycle started counts.

Freshness is judged from arrival time: the receive queue is drained at the cycle start, so what
is read afterwards arrived afterwards; and a frame's arrival is the kernel's receive stamp
(SocketCAN and udp_multicast give one), so that what queued while this process was stalled is
as old as it is, not as fresh as its reading. Units convert here: rev -> rad, and torque = torque
constant x the law's current. Every Set_Input_Torque also feeds the drive's watchdog.

Another host's set-points or mode changes on one of our nodes (Set_Input_Torque, Set_Axis_State,
Set_Controller_Mode) are a ControllerConflict: our own never reach the link (SocketCAN does not
loop them back to the sending socket, and on udp_multicast ``DropOwnEchoes`` removes them).
Other host frames (Estop, Clear_Errors, Set_Limits, RTR requests) are left to the drive, which
reports what they did; frames of nodes not ours are ignored.
"""

from __future__ import annotations

import itertools
import logging
import math
import statistics
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import can

from sarcd.frames.odrive import odrive_protocol
from sarcd.link.base import FrameSpec, Link, LinkError, Sample
from sarcd.schema import option

log = logging.getLogger("sarcd.link.odrive")

TURN = 2.0 * math.pi
IDLE, CLOSED_LOOP_CONTROL = 1, 8
TORQUE_CONTROL, PASSTHROUGH = 1, 1
# What only the one controller of an axis sends: from anyone else, a second controller.
CONTROL_FRAMES = ("Set_Input_Torque", "Set_Axis_State", "Set_Controller_Mode", "Set_Input_Pos",
                  "Set_Input_Vel")
_FEED_PERIOD = 0.02  # s between zero-torque frames while bring-up waits (feeds the watchdog)
# A receive stamp older than this, or from the future (the wall clock stepped, or a bus with
# no stamps of its own), is not believed: the time of reading stands in.
STAMP_MAX_AGE_S = 10.0
# Streamed sampling: at bring-up the interval of this many estimates is measured, and a median
# over this factor of encoder_ms refuses the drive (ODrive's firmware default is 10 ms: a
# 1 kHz loop on it would miss nine estimates in ten and end in FeedbackLost, unexplained).
STREAM_INTERVALS, STREAM_SLACK = 10, 4.0
# The interfaces whose stamps are time.time()'s: the kernel's receive time (SocketCAN,
# udp_multicast) or the sender's send time (virtual). Others stamp with an adapter's clock,
# lined up with time.time() once when the bus opens, and drift from it (kvaser, pcan).
STAMPED_BUSES = ("SocketcanBus", "UdpMulticastBus", "VirtualBus")


def stamps_believed(bus: can.BusABC) -> bool:
    """Whether ``bus``'s receive stamps are on time.time()'s clock (DropOwnEchoes looked
    through)."""
    return type(getattr(bus, "inner", bus)).__name__ in STAMPED_BUSES


@dataclass(frozen=True)
class ODriveLinkConfig:
    sampling: str = option("streamed", choices=("streamed", "rtr"),
                           doc="streamed: the drives send estimates on their own clock; "
                               "rtr: sarcd requests them every cycle")
    torque_constant: float = option(0.04, unit="Nm/A", gt=0.0,
                                    doc="motor.config.torque_constant of the drives: "
                                        "Set_Input_Torque = this x the law's current")
    encoder_ms: float = option(1.0, unit="ms", ge=1.0, le=1000.0,
                               doc="the drives' encoder_msg_rate_ms (streamed sampling), "
                                   "for freshness and the bus-load check")
    heartbeat_ms: float = option(100.0, unit="ms", ge=1.0, le=10_000.0,
                                 doc="the drives' heartbeat_msg_rate_ms, for the bus-load check")
    heartbeat_timeout: float = option(0.5, unit="s", gt=0.0, le=60.0,
                                      doc="no heartbeat from an armed node for this long: "
                                          "fault HeartbeatLost")

    def __post_init__(self) -> None:
        if self.heartbeat_timeout * 1e3 <= self.heartbeat_ms:
            raise ValueError("heartbeat_timeout must exceed one heartbeat period "
                             f"({self.heartbeat_ms} ms)")


@dataclass
class _Node:
    """What the link last heard from one drive."""

    hb_t: float | None = None  # arrival of the last heartbeat
    hb_count: int = 0
    error: int = 0
    state: int = 0
    result: int = 0
    est: tuple[float, float, float] | None = None  # (pos rev, vel rev/s, arrival)
    used: float | None = None  # arrival time of the estimate last handed to the law
    # arrivals of the last estimates, for the stream's interval at bring-up
    arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=STREAM_INTERVALS + 1))
    coarse_at: float = math.inf  # |turns| from which the float32 position is coarser than now


def float32_step(turns: float) -> float:
    """The step between neighbouring float32 values at ``turns`` (an ODrive's pos_estimate)."""
    return math.ldexp(1.0, math.frexp(abs(turns))[1] - 24)


def coarser_than_a_count(counts_per_rev: int) -> float:
    """The |turns| from which a float32 position steps by more than one encoder count."""
    return math.ldexp(1.0, math.frexp(2.0**23 / counts_per_rev)[1])


class ODriveLink(Link):
    NODES = (0, 63)  # the 6-bit node field of every frame ID

    @classmethod
    def build(cls, params: ODriveLinkConfig, bus: can.BusABC | None,
              counts_per_rev: Mapping[int, int], *, period: float, status_rate_hz: float,
              clock: Callable[[], float], warn: Callable[..., None]) -> ODriveLink:
        return cls(bus, list(counts_per_rev), params, clock=clock,  # type: ignore[arg-type]
                   counts_per_rev=counts_per_rev)

    def __init__(self, bus: can.BusABC, nodes: Sequence[int], cfg: ODriveLinkConfig,
                 clock: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time, stamps: bool | None = None,
                 counts_per_rev: Mapping[int, int] | None = None) -> None:
        super().__init__(nodes)
        if len(set(self.nodes)) != len(self.nodes) or not self.nodes:
            raise ValueError(f"ODrive nodes must be distinct and at least one: {self.nodes}")
        self.bus = bus
        self.cfg = cfg
        self.clock = clock
        self.wall = wall  # the clock of python-can's receive stamps
        self.stamps = stamps_believed(bus) if stamps is None else stamps
        self.proto = odrive_protocol()
        self.ids = {n: {name: self.proto.frame_id(name, n) for name in self.proto.messages}
                    for n in self.nodes}
        self.state = {n: _Node() for n in self.nodes}
        self.counts_per_rev = dict(counts_per_rev or {})
        for n, cpr in self.counts_per_rev.items():
            self.state[n].coarse_at = coarser_than_a_count(cpr)
        self.armed = False
        self.t_cycle = 0.0
        self.heartbeats = 0
        self._hb = self.proto["Heartbeat"]
        self._est = self.proto["Get_Encoder_Estimates"]
        self._control = {self.proto[name].cmd: name for name in CONTROL_FRAMES}
        self._max_age = 0.0 if cfg.sampling == "rtr" else cfg.encoder_ms * 1e-3

    # -- the seam ----------------------------------------------------------------------------
    def frames(self) -> list[FrameSpec]:
        out = []
        for n in self.nodes:
            ids = self.ids[n]
            # Ours to send, and in the receive filters: another host's is a conflict.
            out.append(FrameSpec(ids["Set_Input_Torque"], 8, per_cycle=1.0))
            out += [FrameSpec(ids[name], self.proto[name].length) for name in CONTROL_FRAMES[1:]]
            out.append(FrameSpec(ids["Heartbeat"], 8, rate_hz=1e3 / self.cfg.heartbeat_ms))
            est = ids["Get_Encoder_Estimates"]
            if self.cfg.sampling == "rtr":
                # An RTR frame carries no data bytes on the wire, whatever its DLC says.
                out.append(FrameSpec(est, 0, per_cycle=1.0, rx=False))
                out.append(FrameSpec(est, 8, per_cycle=1.0))
            else:
                out.append(FrameSpec(est, 8, rate_hz=1e3 / self.cfg.encoder_ms))
        return out

    def arm(self, timeout: float) -> None:
        deadline = self.clock() + timeout
        while any(s.hb_t is None for s in self.state.values()):
            if self.clock() >= deadline:
                silent = [n for n, s in self.state.items() if s.hb_t is None]
                raise LinkError(silent[0], "BringUp",
                                f"no heartbeat within {timeout:g} s (silent nodes: "
                                f"{', '.join(map(str, silent))})")
            self._receive(min(0.01, max(0.0, deadline - self.clock())))
        t_request = self.clock()
        hb0 = {n: s.hb_count for n, s in self.state.items()}
        for n in self.nodes:
            failed = self.send_errors
            self._send(n, "Clear_Errors", {"Identify": 0})
            self._send(n, "Set_Controller_Mode",
                       {"Control_Mode": TORQUE_CONTROL, "Input_Mode": PASSTHROUGH})
            self._send(n, "Set_Input_Torque", {"Input_Torque": 0.0})
            if self.send_errors > failed:
                # CAN Simple acknowledges nothing: a lost Set_Controller_Mode would arm the
                # drive in its boot mode, POSITION_CONTROL, with our torques a feed-forward.
                raise LinkError(n, "BringUp", f"{self.send_errors - failed} of the bring-up's "
                                              "frames could not be sent; not arming")
            self._send(n, "Set_Axis_State", {"Axis_Requested_State": CLOSED_LOOP_CONTROL})
        next_feed = self.clock() + _FEED_PERIOD
        while True:
            pending = []
            for n, s in self.state.items():
                fresh = s.hb_t is not None and s.hb_t > t_request
                # One heartbeat may have been on its way before Clear_Errors: an error still
                # shown by the second one after the request persists.
                if s.error and s.hb_count - hb0[n] >= 2:
                    raise LinkError(n, "BringUp", f"axis error during bring-up: {self._why(n)}")
                if not (fresh and s.state == CLOSED_LOOP_CONTROL and s.error == 0):
                    pending.append(n)
            if not pending:
                break
            now = self.clock()
            if now >= deadline:
                n = pending[0]
                raise LinkError(n, "BringUp", f"not in CLOSED_LOOP_CONTROL within "
                                              f"{timeout:g} s: {self._why(n)}")
            next_feed = self._fed_wait(now, deadline, next_feed)
        if self.cfg.sampling == "streamed":
            self._check_stream(deadline, next_feed)
        self.armed = True
        log.info("ODrive nodes %s armed (TORQUE_CONTROL, PASSTHROUGH, %s sampling)",
                 ", ".join(map(str, self.nodes)), self.cfg.sampling)

    def _fed_wait(self, now: float, deadline: float, next_feed: float) -> float:
        """One wait of the bring-up: zero torque to every node when the watchdog's feed is
        due, then what arrives until the next feed or the deadline; the next feed's time."""
        if now >= next_feed:
            for m in self.nodes:
                self._send(m, "Set_Input_Torque", {"Input_Torque": 0.0})
            next_feed = now + _FEED_PERIOD
        self._receive(min(0.005, max(0.0, min(deadline, next_feed) - now)))
        return next_feed

    def _check_stream(self, deadline: float, next_feed: float) -> None:
        """Refuse a drive whose estimates come slower than ``encoder_ms`` says: measured over
        the next STREAM_INTERVALS of them, the watchdog fed meanwhile. The measurement has a
        budget of its own (a slow stream needs time to show it is one), at least the
        bring-up's."""
        for s in self.state.values():
            s.arrivals.clear()
        start = self.clock()
        deadline = max(deadline, start + 0.2 + 2 * (STREAM_INTERVALS + 2) *
                       self.cfg.encoder_ms * 1e-3)
        while True:
            short = [n for n, s in self.state.items() if len(s.arrivals) <= STREAM_INTERVALS]
            if not short:
                break
            now = self.clock()
            if now >= deadline:
                n = short[0]
                got = len(self.state[n].arrivals)
                cause = "is the drive's axis.config.can.encoder_msg_rate_ms 0 (off)? Set it" \
                    if got == 0 else "slower than link.encoder_ms says: set the drive's " \
                                     "axis.config.can.encoder_msg_rate_ms"
                raise LinkError(n, "BringUp", f"only {got} Get_Encoder_Estimates in "
                                f"{(now - start) * 1e3:.0f} ms after CLOSED_LOOP_CONTROL "
                                f"({STREAM_INTERVALS + 1} measure the stream): {cause} to "
                                f"link.encoder_ms ({self.cfg.encoder_ms:g}) or use sampling: "
                                "rtr")
            next_feed = self._fed_wait(now, deadline, next_feed)
        for n, s in self.state.items():
            t = list(s.arrivals)
            interval = statistics.median(b - a for a, b in itertools.pairwise(t))
            if interval > STREAM_SLACK * self.cfg.encoder_ms * 1e-3:
                raise LinkError(n, "BringUp", f"Get_Encoder_Estimates every "
                                f"{interval * 1e3:.1f} ms (median of {STREAM_INTERVALS}), but "
                                f"link.encoder_ms is {self.cfg.encoder_ms:g}: set the drive's "
                                "axis.config.can.encoder_msg_rate_ms to it (the firmware's "
                                "default is 10) or link.encoder_ms to the drive's")
            log.info("node %d: estimates every %.2f ms (median)", n, interval * 1e3)

    def start_cycle(self, k: int) -> None:
        self._receive(0.0)  # everything that arrived before this cycle, with its arrival time
        self.t_cycle = self.clock()
        if self.cfg.sampling == "rtr":
            for n in self.nodes:
                self._request(n, "Get_Encoder_Estimates")

    def collect(self, deadline: float) -> dict[int, Sample]:
        out: dict[int, Sample] = {}
        # What came since start_cycle first: pipelined, a whole sleep lies between them, and
        # the estimate start_cycle took would pass for fresh while a newer one waits.
        self._receive(0.0)
        drained = False
        while True:
            for n in self.nodes:
                if n not in out and (sample := self._fresh(n)) is not None:
                    out[n] = sample
            if len(out) == len(self.nodes) or drained:
                break
            # Past the deadline, one last look at what is queued already: if it was this
            # process that was preempted, the drive's answers are waiting in the socket.
            left = deadline - self.clock()
            drained = left <= 0.0
            self._receive(max(0.0, left))
        self._check_heartbeats(self.clock())
        for n, sample in out.items():
            self.state[n].used = sample.t_rx
        return out

    def command(self, node: int, current: float, enable: bool) -> None:
        ok = enable and math.isfinite(current)  # a NaN never reaches the bus
        torque = self.cfg.torque_constant * current if ok else 0.0
        self._send(node, "Set_Input_Torque", {"Input_Torque": torque})

    def disarm(self) -> None:
        for n in self.nodes:
            for name, values in (("Set_Input_Torque", {"Input_Torque": 0.0}),
                                 ("Set_Axis_State", {"Axis_Requested_State": IDLE})):
                try:
                    self._send(n, name, values)
                except Exception:  # disarm runs on every fault path: it must go on
                    self.send_errors += 1
                    log.exception("node %d: %s on disarm failed", n, name)
        self.armed = False

    # -- frames ------------------------------------------------------------------------------
    def _fresh(self, n: int) -> Sample | None:
        s = self.state[n]
        if s.est is None:
            return None
        pos, vel, t_rx = s.est
        if t_rx < self.t_cycle - self._max_age or (s.used is not None and t_rx <= s.used):
            return None
        enabled = s.state == CLOSED_LOOP_CONTROL and s.error == 0
        fault = None
        if self.armed and s.hb_t is not None and not enabled:
            fault = ("DriveFault", self._why(n))
        if abs(pos) >= s.coarse_at:
            self._coarse(n, pos)
        return Sample(q=pos * TURN, qdot=vel * TURN, t_rx=t_rx, enabled=enabled, fault=fault)

    def _coarse(self, n: int, pos: float) -> None:
        """Warn, once per doubling of the step, that the drive's float32 position no longer
        resolves its encoder: the law then acts on a position quantised that coarsely."""
        step, cpr = float32_step(pos), self.counts_per_rev[n]
        self.state[n].coarse_at = math.ldexp(step, 24)  # where the step doubles next
        log.warning("node %d: at %.0f turns the ODrive's float32 position steps by %.3g turns, "
                    "%.3g counts of %d a turn (%.2g rad): set its position nearer zero "
                    "(Set_Absolute_Position) to have the encoder's resolution back",
                    n, pos, step, step * cpr, cpr, step * TURN)

    def _check_heartbeats(self, now: float) -> None:
        if not self.armed:
            return
        for n, s in self.state.items():
            if s.hb_t is None or now - s.hb_t > self.cfg.heartbeat_timeout:
                age = "never" if s.hb_t is None else f"{(now - s.hb_t) * 1e3:.0f} ms ago"
                raise LinkError(n, "HeartbeatLost", f"last heartbeat {age} (timeout "
                                                    f"{self.cfg.heartbeat_timeout:g} s)")

    def _why(self, n: int) -> str:
        s = self.state[n]
        return (f"state {self.proto.choice('Heartbeat', 'Axis_State', s.state)}, axis error "
                f"{self.proto.error_names(s.error)}, procedure result "
                f"{self.proto.choice('Heartbeat', 'Procedure_Result', s.result)}")

    def _receive(self, timeout: float) -> None:
        """Handle what arrives within ``timeout`` (at least what is queued already)."""
        msg = self._recv(timeout)
        while msg is not None:
            self._handle(msg, self._arrival(msg))
            msg = self._recv(0.0)

    def _arrival(self, msg: can.Message) -> float:
        """When ``msg`` arrived, on ``clock``: now, less the age its receive stamp gives."""
        now = self.clock()
        if not self.stamps:
            return now
        age = self.wall() - msg.timestamp
        return now - age if 0.0 <= age <= STAMP_MAX_AGE_S else now

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout)
        except can.CanError as exc:
            raise LinkError(None, "BusError", str(exc)) from exc

    def _handle(self, msg: can.Message, now: float) -> None:
        if msg.is_remote_frame or msg.is_extended_id or msg.is_error_frame:
            return
        node, cmd = self.proto.split(msg.arbitration_id)
        s = self.state.get(node)
        if s is None:
            return
        if cmd == self._hb.cmd:
            if len(msg.data) != self._hb.length:
                self.bad_frames["wrong_length"] += 1
                return
            v = self._hb.decode(bytes(msg.data))
            s.hb_t, s.error = now, int(v["Axis_Error"])
            s.hb_count += 1
            s.state, s.result = int(v["Axis_State"]), int(v["Procedure_Result"])
            self.heartbeats += 1
        elif cmd == self._est.cmd:
            if len(msg.data) != self._est.length:
                self.bad_frames["wrong_length"] += 1
                return
            v = self._est.decode(bytes(msg.data))
            pos, vel = v["Pos_Estimate"], v["Vel_Estimate"]
            if not (math.isfinite(pos) and math.isfinite(vel)):
                self.bad_frames["non_finite"] += 1
                return
            s.est = (pos, vel, now)
            s.arrivals.append(now)
        elif cmd in self._control:
            raise LinkError(node, "ControllerConflict",
                            f"{self._control[cmd]} from another host on node {node}")

    def _send(self, node: int, name: str, values: dict[str, float]) -> None:
        data = self.proto[name].encode(values)
        self._put(can.Message(arbitration_id=self.ids[node][name], data=data,
                              is_extended_id=False))

    def _request(self, node: int, name: str) -> None:
        self._put(can.Message(arbitration_id=self.ids[node][name], is_remote_frame=True,
                              dlc=self.proto[name].length, is_extended_id=False))

    def _put(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            self.send_errors += 1
            log.debug("send failed: %s", exc)
