"""The emulated drive on the bus: Sync -> DriveFeedback, CurrentCommand -> zero-order hold.

Like a real drive it keeps itself safe: a disabled state that ignores set-points, a command
watchdog whose fault is latched until the controller disables and re-enables, and a heartbeat.
The plant is advanced to the wall-clock "now" before every frame is handled, so it runs in real
time at its own rate whatever the bus does; and once a cycle, shortly before the next Sync is
due, so that the Sync finds it nearly there and its answer is not held up by the plant steps
since the last frame (a real drive's physics needs no catching up).
"""

from __future__ import annotations

import heapq
import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import can

from drive_emulator.faults import Injector
from drive_emulator.plant_clock import PlantClock
from sarcd.frames.native import FrameError, Protocol
from sarcd.frames.states import DriveFault, DriveState
from sarcd.host.rt import freeze_heap
from sarcd.plant.encoder import wrap_int32
from sarcd.plant.plant import Plant

if TYPE_CHECKING:
    from drive_emulator.config import EmulatorConfig

log = logging.getLogger("drive-emulator")

DISABLED, ENABLED, FAULT = DriveState.Disabled, DriveState.Enabled, DriveState.Fault
FAULT_NONE, FAULT_TIMEOUT, FAULT_OVERCURRENT, FAULT_ENCODER = (
    DriveFault.NoFault, DriveFault.CommandTimeout, DriveFault.OverCurrent, DriveFault.EncoderError)
SYNC_EVERY_NODE = 0  # the node field of the one Sync that serves every drive
# The plant is run ahead to this share of the Sync interval after a Sync, so that the next
# one, if it comes on time, finds at most the rest of it to integrate; a Sync that comes
# early is answered as before. Sync intervals over MAX_SYNC_INTERVAL_S are not anticipated.
PRE_ADVANCE_AT = 0.75
MAX_SYNC_INTERVAL_S = 0.1


def receive_ids(proto: Protocol, nodes: Sequence[int]) -> list[int]:
    """Every DBC frame of these nodes, and the one Sync of every node: what drives receive."""
    return sorted({codec.frame_id(n) for codec in proto.messages.values() for n in nodes})


class DriveNode:
    def __init__(self, bus: can.BusABC, cfg: EmulatorConfig, protocol: Protocol | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.cfg = cfg
        self.proto = protocol or Protocol(node_id=cfg.bus.node_id)
        self.clock = clock
        self.plant = Plant(cfg.plant)
        self.state = DISABLED
        self.fault = FAULT_NONE
        self.setpoint = 0.0
        self.last_command: float | None = None
        self.next_heartbeat = 0.0
        self.heartbeat = 0
        self.counts: Counter[str] = Counter()
        self.plant_clock = PlantClock(self.plant, self.counts)
        self.faults: Counter[str] = Counter()
        self.inject = Injector(cfg.faults)
        self.t_enabled: float | None = None  # first enable: the clock of the injections
        self.pending: list[tuple[float, int, int, bytes]] = []  # delayed frames, a heap
        self._seq = 0
        self._held: bytes | None = None  # a feedback held back to be sent out of order
        self._last_fb: bytes | None = None
        self._ids = self.proto.ids
        self._fb = self.proto["DriveFeedback"]
        self._vmax = self._fb.by_name["Velocity"].maximum  # what the frame can carry
        self._status = self.proto["DriveStatus"]
        self._last_sync: float | None = None
        self._sync_interval: float | None = None

    # -- time -----------------------------------------------------------------------------
    def advance_to(self, now: float) -> None:
        """Run the plant up to ``now`` under the current held since the last frame."""
        self.plant_clock.advance_to(now, self.output_current)

    def pre_advance_at(self, now: float) -> float | None:
        """When the loop should wake (and ``tick``) to run the plant ahead of the next Sync:
        PRE_ADVANCE_AT of the last Sync interval after the last Sync; None once that is past,
        or with no interval to go by."""
        if self._sync_interval is None or self._last_sync is None:
            return None
        t = self._last_sync + PRE_ADVANCE_AT * self._sync_interval
        return t if t > now else None

    def next_wake(self, now: float) -> float | None:
        """The soonest a run loop must wake for this drive besides frames and its poll: a
        delayed frame's due time or the pre-advance mark; None for neither."""
        due = [t for t in (self.pending[0][0] if self.pending else None,
                           self.pre_advance_at(now)) if t is not None]
        return min(due) if due else None

    def output_current(self) -> float:
        return self.setpoint if self.state == ENABLED else 0.0

    # -- frames ---------------------------------------------------------------------------
    def handle(self, msg: can.Message, now: float) -> None:
        self.advance_to(now)
        try:
            name, node, values = self.proto.decode(msg.arbitration_id, bytes(msg.data))
        except FrameError as exc:
            self.counts[f"bad_{exc.kind}"] += 1
            return
        if node != self.proto.node_id and not (name == "Sync" and node == SYNC_EVERY_NODE):
            self.counts["other_node"] += 1
            return
        if name == "Sync":
            self.counts["sync"] += 1
            self.send_feedback(int(values["Counter"]), now)
            if self._last_sync is not None:
                interval = now - self._last_sync
                self._sync_interval = interval if interval <= MAX_SYNC_INTERVAL_S else None
            self._last_sync = now
        elif name == "CurrentCommand":
            self.counts["command"] += 1
            self.on_command(values, now)
        else:
            self.counts[f"rx_{name}"] += 1

    def on_command(self, values: dict[str, float], now: float) -> None:
        enable = values["Enable"] == 1
        self.last_command = now
        if not enable:
            if self.state == FAULT:
                log.info("fault %d cleared by disable", self.fault)
            self.state, self.fault, self.setpoint = DISABLED, FAULT_NONE, 0.0
            return
        if self.state == FAULT:
            return  # latched: only a disable clears it
        limit = self.cfg.drive.overcurrent
        if limit is not None and abs(values["Current"]) > limit:
            self.trip(FAULT_OVERCURRENT, "OverCurrent")
            return
        if self.state == DISABLED:
            log.info("enabled")
            if self.t_enabled is None:
                self.t_enabled = now
        self.state = ENABLED
        self.setpoint = values["Current"]

    def trip(self, code: int, name: str) -> None:
        self.state, self.fault, self.setpoint = FAULT, code, 0.0
        self.faults[name] += 1
        log.warning("fault %s: output off until the controller disables and re-enables", name)

    def send_feedback(self, counter: int, now: float) -> None:
        fb = self.plant.feedback()
        injecting = self.inject.active and self.state == ENABLED and self.t_enabled is not None
        plan = self.inject.plan(now - self.t_enabled) if injecting else None
        counts, velocity = fb.counts, max(-self._vmax, min(self._vmax, fb.velocity))
        if plan is not None:
            counts += plan.spike
            if plan.velocity_extreme:
                velocity = self._vmax if velocity >= 0 else -self._vmax
        counts = wrap_int32(counts + self.cfg.drive.position_offset)
        data = self._fb.encode({
            "Position": counts, "Velocity": velocity,
            "Counter": counter, "Enabled": int(self.state == ENABLED),
            "Fault": int(self.state == FAULT), "EncoderError": int(self.fault == FAULT_ENCODER)})
        fid = self._ids["DriveFeedback"]
        if plan is None:
            self._send(fid, data)
            return
        frames: list[bytes] = []
        if plan.send:
            if plan.wrong_length_first:
                frames.append(data[:3])
            if plan.stale_first and self._last_fb is not None:
                self.inject.injected["stale"] += 1
                frames.append(self._last_fb)
            if plan.hold and self._held is None:
                self._held = data
            else:
                frames.append(data)
                if plan.duplicate:
                    frames.append(data)
                if self._held is not None:  # the one held back goes after this one
                    frames.append(self._held)
                    self._held = None
            self._last_fb = data
        for f in frames:
            if plan.delay_s:
                self._seq += 1
                heapq.heappush(self.pending, (now + plan.delay_s, self._seq, fid, f))
            else:
                self._send(fid, f)

    def flush_delayed(self, now: float) -> None:
        while self.pending and self.pending[0][0] <= now:
            _, _, fid, data = heapq.heappop(self.pending)
            self._send(fid, data)

    def tick(self, now: float) -> None:
        """Watchdog, heartbeat, delayed frames, injected faults; call every few milliseconds."""
        self.advance_to(now)
        self.flush_delayed(now)
        if self.state == ENABLED and self.t_enabled is not None:
            kind = self.inject.due_fault(now - self.t_enabled)
            if kind == "OverCurrent":
                self.trip(FAULT_OVERCURRENT, "OverCurrent")
            elif kind == "EncoderError":
                self.trip(FAULT_ENCODER, "EncoderError")
        wd = self.cfg.drive.watchdog_ms * 1e-3
        if self.state == ENABLED and self.last_command is not None and \
                now - self.last_command > wd:
            self.trip(FAULT_TIMEOUT, "CommandTimeout")
        if now >= self.next_heartbeat:
            self.next_heartbeat = now + 1.0 / self.cfg.drive.heartbeat_hz
            self.heartbeat = (self.heartbeat + 1) & 0xFF
            since = 0.0 if self.last_command is None else (now - self.last_command) * 1e3
            data = self._status.encode({
                "State": self.state, "FaultCode": self.fault,
                "MeasuredCurrent": max(-65.534, min(65.534, self.plant.current)),
                "TimeSinceCommand": min(6553.5, since), "Heartbeat": self.heartbeat})
            self._send(self._ids["DriveStatus"], data)

    def _send(self, arbitration_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                      is_extended_id=False))
        except can.CanError as exc:
            self.counts["send_error"] += 1
            log.debug("send failed: %s", exc)

    # -- process --------------------------------------------------------------------------
    def run(self, should_stop: Callable[[], bool], duration: float | None = None) -> None:
        """Serve the bus until ``should_stop()`` or ``duration`` seconds have passed."""
        freeze_heap()
        start = self.clock()
        poll = min(0.005, 0.5 * self.cfg.drive.watchdog_ms * 1e-3)
        while not should_stop():
            now = self.clock()
            due = self.next_wake(now)
            wait = poll if due is None else max(0.0, min(poll, due - now))
            msg = self.bus.recv(timeout=wait)
            # Everything already queued is handled before the watchdog looks: if this process
            # was the one preempted, the commands did arrive in time, as on a real drive.
            while msg is not None:
                self.handle(msg, self.clock())
                msg = self.bus.recv(timeout=0.0)
            now = self.clock()
            self.tick(now)
            if duration is not None and now - start >= duration:
                break
