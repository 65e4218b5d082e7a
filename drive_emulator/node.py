"""The emulated drive on the bus: Sync -> DriveFeedback, CurrentCommand -> zero-order hold.

Like a real drive it keeps itself safe: a disabled state that ignores set-points, a command
watchdog whose fault is latched until the controller disables and re-enables, and a heartbeat.
The plant is advanced to the wall-clock "now" before every frame is handled, so it runs in real
time at its own rate whatever the bus does.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable

import can

from drive_emulator.config import EmulatorConfig
from drive_emulator.plant import Plant
from sarcd.protocol import FrameError, Protocol
from sarcd.rt import freeze_heap

log = logging.getLogger("drive-emulator")

DISABLED, ENABLED, FAULT = 0, 1, 2
FAULT_NONE, FAULT_TIMEOUT, FAULT_OVERCURRENT, FAULT_ENCODER = 0, 1, 2, 3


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
        self.t_plant: float | None = None
        self.last_command: float | None = None
        self.next_heartbeat = 0.0
        self.heartbeat = 0
        self.counts: Counter[str] = Counter()
        self.faults: Counter[str] = Counter()
        self._ids = self.proto.ids
        self._fb = self.proto["DriveFeedback"]
        self._status = self.proto["DriveStatus"]

    # -- time -----------------------------------------------------------------------------
    def advance_to(self, now: float) -> None:
        """Run the plant up to ``now`` under the current held since the last frame."""
        if self.t_plant is None:
            self.t_plant = now
            return
        dt = now - self.t_plant
        if dt > 0.0:
            self.plant.advance(dt, self.output_current())
            self.t_plant = now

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
        if node != self.proto.node_id:
            self.counts["other_node"] += 1
            return
        if name == "Sync":
            self.counts["sync"] += 1
            self.send_feedback(int(values["Counter"]))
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
        self.state = ENABLED
        self.setpoint = values["Current"]

    def trip(self, code: int, name: str) -> None:
        self.state, self.fault, self.setpoint = FAULT, code, 0.0
        self.faults[name] += 1
        log.warning("fault %s: output off until the controller disables and re-enables", name)

    def send_feedback(self, counter: int) -> None:
        fb = self.plant.feedback()
        data = self._fb.encode({
            "Position": fb.counts, "Velocity": max(-524.287, min(524.287, fb.velocity)),
            "Counter": counter, "Enabled": int(self.state == ENABLED),
            "Fault": int(self.state == FAULT), "EncoderError": int(self.fault == FAULT_ENCODER)})
        self._send(self._ids["DriveFeedback"], data)

    def tick(self, now: float) -> None:
        """Watchdog and heartbeat; call at least every few milliseconds."""
        self.advance_to(now)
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
            msg = self.bus.recv(timeout=poll)
            now = self.clock()
            if msg is not None:
                self.handle(msg, now)
            self.tick(now)
            if duration is not None and now - start >= duration:
                break
