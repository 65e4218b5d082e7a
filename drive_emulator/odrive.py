"""An emulated ODrive axis on the bus: ODrive CAN Simple (0.6) in front of the stick-slip plant.

The frames are those of ``dbc/odrive-cansimple.dbc``; the axis logic is
``drive_emulator.odrive_state``. As on the firmware, a "Get" message is answered on its own ID
when it arrives as an RTR frame or with no data; the cyclic messages (heartbeat, encoder
estimates, and optionally Iq and torques) are sent on their own periods. Data frames with a
drive-to-host command on our ID are our own echoes (udp_multicast hands them back) or another
drive's, and are ignored without feeding the watchdog.

The plant runs in real time as in ``drive_emulator.node``: it is advanced to "now" under the held
current before every frame and every tick. Units: the plant is in rad and A; the bus in rev
(turns), rev/s and Nm.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import can

from drive_emulator.odrive_state import CONTROLLER_PERIOD, ODriveParams, ODriveState
from drive_emulator.plant_clock import PlantClock
from sarcd.frames.odrive import odrive_protocol
from sarcd.host.bus import open_bus
from sarcd.plant.encoder import position_from_counts
from sarcd.plant.plant import Plant, PlantParams
from sarcd.schema import option

if TYPE_CHECKING:
    from drive_emulator.config import EmulatorConfig

log = logging.getLogger("drive-emulator.odrive")

TURN = 2.0 * math.pi
_GET = ("Get_Error", "Get_Encoder_Estimates", "Get_Iq", "Get_Torques")
_TO_HOST = ("Heartbeat", *_GET)


@dataclass(frozen=True)
class ODriveConfig:
    plant: PlantParams = option(PlantParams(), doc="motor, friction, encoder")
    axis: ODriveParams = option(ODriveParams(), doc="the axis configuration")
    heartbeat_ms: float = option(100.0, unit="ms", ge=0.0, le=60_000.0,
                                 doc="axis.config.can.heartbeat_msg_rate_ms; 0 = off")
    encoder_ms: float = option(10.0, unit="ms", ge=0.0, le=60_000.0,
                               doc="axis.config.can.encoder_msg_rate_ms (1 ms at the fastest); "
                                   "0 = off (RTR only)")
    iq_ms: float = option(0.0, unit="ms", ge=0.0, le=60_000.0,
                          doc="axis.config.can.iq_msg_rate_ms; 0 = off (RTR only)")
    torques_ms: float = option(0.0, unit="ms", ge=0.0, le=60_000.0,
                               doc="axis.config.can.torques_msg_rate_ms; 0 = off (RTR only)")
    position_offset: float = option(0.0, unit="rev", ge=-1e9, le=1e9,
                                    doc="pos_estimate at the motor's q = 0 (an absolute encoder, "
                                        "or a position set by Set_Absolute_Position); sent as "
                                        "float32, whose step grows with the distance from zero")

    def __post_init__(self) -> None:
        for name in ("heartbeat_ms", "encoder_ms", "iq_ms", "torques_ms"):
            v = getattr(self, name)
            if 0.0 < v < 1.0:
                raise ValueError(f"{name}: the drive's tick is 1 ms; 0 (off) or at least 1")


class ODriveAxis:
    """One ODrive axis at ``node_id`` on ``bus``; ``run`` serves it (one thread per axis)."""

    def __init__(self, bus: can.BusABC, node_id: int, cfg: ODriveConfig,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.node_id = node_id
        self.cfg = cfg
        self.clock = clock
        self.proto = odrive_protocol()
        self.ids = {name: self.proto.frame_id(name, node_id) for name in self.proto.messages}
        self.plant = Plant(cfg.plant)
        self.axis = ODriveState(cfg.axis, clock())
        self.counts: Counter[str] = Counter()
        self.plant_clock = PlantClock(self.plant, self.counts)
        self.silent: set[str] = set()  # message names withheld, for fault tests
        self._errors: queue.SimpleQueue[int] = queue.SimpleQueue()  # injected, from any thread
        periods = {"Heartbeat": cfg.heartbeat_ms, "Get_Encoder_Estimates": cfg.encoder_ms,
                   "Get_Iq": cfg.iq_ms, "Get_Torques": cfg.torques_ms}
        self.periods = {k: v * 1e-3 for k, v in periods.items() if v > 0.0}
        self.next_due = dict.fromkeys(self.periods, 0.0)
        self._handlers: dict[str, Callable[[dict[str, float]], None]] = {
            "Set_Axis_State": lambda v: self.axis.request_state(int(v["Axis_Requested_State"]),
                                                                self.position()),
            "Set_Controller_Mode": lambda v: self.axis.set_controller_mode(
                int(v["Control_Mode"]), int(v["Input_Mode"]), self.position()),
            "Set_Input_Torque": lambda v: self.axis.set_input_torque(v["Input_Torque"]),
            "Set_Input_Pos": lambda v: self.axis.set_input_pos(v["Input_Pos"], v["Vel_FF"],
                                                               v["Torque_FF"]),
            "Set_Input_Vel": lambda v: self.axis.set_input_vel(v["Input_Vel"],
                                                               v["Input_Torque_FF"]),
            "Set_Pos_Gain": lambda v: self.axis.set_pos_gain(v["Pos_Gain"]),
            "Set_Vel_Gains": lambda v: self.axis.set_vel_gains(v["Vel_Gain"],
                                                               v["Vel_Integrator_Gain"]),
            "Set_Limits": lambda v: self.axis.set_limits(v["Velocity_Limit"], v["Current_Limit"]),
            "Clear_Errors": lambda v: self.axis.clear_errors(),
            "Estop": lambda v: self.axis.estop(),
        }

    # -- faults from outside ---------------------------------------------------------------
    def inject_error(self, bits: int) -> None:
        """Raise ODrive.Error ``bits`` on the axis at its next tick (thread-safe)."""
        self._errors.put(bits)

    # -- the plant ---------------------------------------------------------------------------
    def velocity(self) -> float:
        """The drive's velocity estimate, rev/s."""
        return self.plant.tracker.vel / TURN

    def position(self) -> float:
        """The encoder position, rev (the count's centre, as the simulator reads it)."""
        cpr = self.cfg.plant.encoder.counts_per_rev
        return position_from_counts(self.plant.feedback().counts, cpr) / TURN + \
            self.cfg.position_offset

    def output_current(self) -> float:
        """The current the axis drives into the motor now (A), as the other profiles name it."""
        return self.axis.iq_setpoint(self.velocity())

    def advance_to(self, now: float) -> None:
        if self.axis.closes_velocity_loop:  # a controller with state: stepped at its period
            self.plant_clock.advance_to(now, self._controller_current, CONTROLLER_PERIOD)
        else:
            self.plant_clock.advance_to(now, self.output_current)

    def _controller_current(self) -> float:
        return self.axis.control(self.position(), self.velocity()) / self.axis.p.torque_constant

    # -- frames ------------------------------------------------------------------------------
    def handle(self, msg: can.Message, now: float) -> None:
        node, cmd = self.proto.split(msg.arbitration_id)
        if node != self.node_id or msg.is_extended_id:
            return
        self.advance_to(now)
        m = self.proto.by_cmd.get(cmd)
        request = msg.is_remote_frame or msg.dlc == 0
        if m is not None and m.name in _TO_HOST and not request:
            self.counts["echo"] += 1  # ours, or another drive on our id: not to the axis
            return
        self.axis.feed(now)
        if m is None:
            self.counts["unsupported"] += 1
            return
        if m.name in _GET:
            self.counts[f"rtr_{m.name}"] += 1
            self.send(m.name)
            return
        handler = self._handlers.get(m.name)
        if handler is None:
            self.counts["unsupported"] += 1
            return
        if msg.is_remote_frame and m.length:
            self.counts["bad_rtr"] += 1
            return
        # The firmware reads a command's signals from the frame whatever its length (hosts send
        # Set_Axis_State as 4 bytes); missing bytes read as zero here.
        data = bytes(msg.data)[:m.length].ljust(m.length, b"\0")
        if len(msg.data) != m.length:
            self.counts["odd_length"] += 1
        self.counts[m.name] += 1
        values = m.decode(data)
        before = self.axis.state
        handler(values)
        if self.axis.state != before:
            log.info("node %d: state %s -> %s", self.node_id,
                     self.proto.choice("Heartbeat", "Axis_State", before),
                     self.proto.choice("Heartbeat", "Axis_State", self.axis.state))

    def payload(self, name: str) -> bytes:
        a, vel = self.axis, self.velocity()
        kt = a.p.torque_constant
        if name == "Heartbeat":
            values = {"Axis_Error": a.axis_error, "Axis_State": a.state,
                      "Procedure_Result": a.procedure_result, "Trajectory_Done_Flag": 1}
        elif name == "Get_Encoder_Estimates":
            values = {"Pos_Estimate": self.position(), "Vel_Estimate": vel}
        elif name == "Get_Error":
            values = {"Active_Errors": a.active_errors, "Disarm_Reason": a.disarm_reason}
        elif name == "Get_Iq":
            values = {"Iq_Setpoint": a.iq_setpoint(vel), "Iq_Measured": self.plant.current}
        else:  # Get_Torques
            values = {"Torque_Target": a.torque_setpoint(vel),
                      "Torque_Estimate": kt * self.plant.current}
        return self.proto[name].encode(values)

    def send(self, name: str) -> None:
        if name in self.silent:
            self.counts[f"withheld_{name}"] += 1
            return
        try:
            self.bus.send(can.Message(arbitration_id=self.ids[name], data=self.payload(name),
                                      is_extended_id=False))
            self.counts[f"tx_{name}"] += 1
        except can.CanError as exc:
            self.counts["send_error"] += 1
            log.debug("send failed: %s", exc)

    def tick(self, now: float) -> None:
        """Errors, watchdog and the cyclic messages; call at least every few milliseconds."""
        self.advance_to(now)
        while not self._errors.empty():
            bits = self._errors.get()
            log.warning("node %d: injected error %s", self.node_id, self.proto.error_names(bits))
            self.axis.fail(bits)
        was_armed = self.axis.armed
        self.axis.check(now)
        if was_armed and not self.axis.armed:
            log.warning("node %d: disarmed, %s", self.node_id,
                        self.proto.error_names(self.axis.disarm_reason))
        for name, period in self.periods.items():
            if now >= self.next_due[name]:
                self.send(name)
                # On the drive's own grid, as its timer runs: after a stall, one message and
                # the next on the grid (a fresh start from "now" would stretch every interval
                # by this process's lateness, which a host measures).
                due = self.next_due[name] + period
                while due <= now:
                    due += period
                self.next_due[name] = due

    def next_event(self) -> float:
        return min(self.next_due.values(), default=self.clock() + 0.005)

    # -- process -----------------------------------------------------------------------------
    def run(self, should_stop: Callable[[], bool], duration: float | None = None) -> None:
        """Serve the bus until ``should_stop()`` or ``duration`` seconds have passed."""
        start = self.clock()
        while not should_stop():
            wait = min(0.005, max(0.0, self.next_event() - self.clock()))
            msg = self.bus.recv(timeout=wait)
            while msg is not None:
                self.handle(msg, self.clock())
                msg = self.bus.recv(timeout=0.0)
            now = self.clock()
            self.tick(now)
            if duration is not None and now - start >= duration:
                break


@dataclass(frozen=True)
class EmulatedODrive(ODriveConfig):
    """The emulator's ``profile: {kind: odrive}``: an ODrive axis whose plant is the top-level
    ``plant:``."""

    encoder_ms: float = option(1.0, unit="ms", ge=0.0, le=60_000.0,
                               doc="axis.config.can.encoder_msg_rate_ms, sarcd's odrive link "
                                   "default; 0 = off (RTR only)")


def run_axes(axes: Sequence[ODriveAxis], should_stop: Callable[[], bool]) -> None:
    """Serve ``axes``, one thread each (an ODrive has a CAN controller per board), until
    ``should_stop()``."""
    threads = [threading.Thread(target=a.run, args=(should_stop,), name=f"odrive-{a.node_id}",
                                daemon=True) for a in axes]
    for th in threads:
        th.start()
    for th in threads:
        th.join()


def emulate(bus: can.BusABC, params: ODriveConfig, drives: Sequence[EmulatorConfig],
            should_stop: Callable[[], bool],
            clock: Callable[[], float] = time.monotonic) -> dict[str, dict[str, Any]]:
    """``drive-emulator --profile odrive``: ``drives`` (one single-drive config each, its node
    id and plant), the first on ``bus``, each other on a connection of its own, served until
    ``should_stop()``; what each did, by node."""
    buses = [bus]
    try:
        buses += [open_bus(d.bus) for d in drives[1:]]
        axes = [ODriveAxis(b, d.bus.node_id, replace(params, plant=d.plant), clock)
                for b, d in zip(buses, drives, strict=True)]
        run_axes(axes, should_stop)
    finally:
        for b in buses[1:]:
            b.shutdown()
    return {str(a.node_id): {"frames": dict(a.counts), "state": a.axis.state,
                             "errors": a.axis.active_errors | a.axis.disarm_reason}
            for a in axes}
