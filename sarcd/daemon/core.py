"""The control cycle and its safety state machine.

Each cycle: Sync(counter) -> wait for the DriveFeedback echoing the counter, until a deadline
inside the cycle -> law step -> CurrentCommand(counter). Missing feedback holds the last command;
``max_missed_feedback`` in a row, a drive fault, a second controller on the node, or a non-finite
value trips a fault: zero current, drive disabled, run ended (exit 1; systemd restarts it).

States (ControllerStatus.State): Starting -> WaitFeedback -> Running -> Fault | Stopped.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import can

from sarcd import config, trajectory
from sarcd.busstats import worst_case_bits
from sarcd.loop import Deadlines, Histogram
from sarcd.metrics import summary as record_summary
from sarcd.protocol import FrameError, Protocol
from sarcd.record import COLUMNS, Recorder
from sarcd.rt import RealtimeConfig, freeze_heap
from sarcd.schema import ConfigError, option
from sarcd.units import position_from_counts

log = logging.getLogger("sarcd")

STARTING, WAIT_FEEDBACK, RUNNING, FAULT, STOPPED = 0, 1, 2, 3, 4
STATE_NAMES = {STARTING: "Starting", WAIT_FEEDBACK: "WaitFeedback", RUNNING: "Running",
               FAULT: "Fault", STOPPED: "Stopped"}
FAULT_CODES = {"FeedbackLost": 1, "DriveFault": 2, "NonFinite": 3, "BusError": 4,
               "ControllerConflict": 5, "EncoderError": 6, "BadFeedback": 7}


@dataclass(frozen=True)
class DaemonConfig(config.LawConfig):
    bus: config.BusConfig = option(config.BusConfig(), doc="CAN bus")
    loop: config.LoopConfig = option(config.LoopConfig(), doc="control loop timing")
    counts_per_rev: int = option(16384, unit="counts/rev", ge=4, le=2**24,
                                 doc="the drive's encoder resolution")
    max_velocity: float = option(
        200.0, unit="rad/s", gt=0.0,
        doc="feedback implying a faster motion (its velocity, or its position step since the "
            "last good sample) is implausible: counted, held like a missed one, and "
            "max_missed_feedback in a row trip BadFeedback")
    realtime: RealtimeConfig = option(RealtimeConfig(), doc="scheduling, memory locking")
    keep_seconds: float = option(120.0, unit="s", gt=0.0,
                                 doc="history kept in memory for the summary when not "
                                     "recording to a file (bounded for long runs)")


class StartupError(RuntimeError):
    pass


def bus_load_pct(cfg: DaemonConfig, proto: Protocol | None = None) -> float:
    """Worst-case share of the bitrate taken by the control frames and both heartbeats, with
    the frame lengths the DBC gives."""
    proto = proto or Protocol(node_id=cfg.bus.node_id)
    cycle = sum(worst_case_bits(proto[n].length) for n in ("Sync", "CurrentCommand",
                                                           "DriveFeedback"))
    heartbeats = (worst_case_bits(proto["ControllerStatus"].length) * cfg.loop.status_rate_hz +
                  worst_case_bits(proto["DriveStatus"].length) * 100.0)  # the drive's at most
    bitrate = cfg.bus.bitrate or 1_000_000
    return 100.0 * (cycle * cfg.loop.rate_hz + heartbeats) / bitrate


def check(cfg: DaemonConfig, source: str) -> None:
    """What the per-key schema cannot see: the rate against the bitrate."""
    load = bus_load_pct(cfg)
    if load > cfg.bus.max_load_pct:
        raise ConfigError(source, "loop.rate_hz",
                          f"{cfg.loop.rate_hz:g} Hz needs up to {load:.0f}% of "
                          f"{cfg.bus.bitrate or 1_000_000} bit/s, above bus.max_load_pct "
                          f"{cfg.bus.max_load_pct:g}%; lower the rate or raise the bitrate")


# What a reload may change at a cycle boundary: the law's gains and limits. Everything else
# shapes the bus, the schedule or the meaning of the estimates, and needs a restart.
RELOADABLE = ("sarc", "pd")


def reload_changes(old: DaemonConfig, new: DaemonConfig) -> list[str]:
    """The reloadable sections that differ; ReloadError names a change that needs a restart."""
    fixed = [f.name for f in fields(DaemonConfig) if f.name not in RELOADABLE and
             getattr(old, f.name) != getattr(new, f.name)]
    if fixed:
        raise ReloadError(f"{', '.join(fixed)} changed; that needs a restart")
    if old.sarc.initial != new.sarc.initial:
        raise ReloadError("sarc.initial changed; initial estimates apply only at start")
    return [name for name in RELOADABLE if getattr(old, name) != getattr(new, name)]


class ReloadError(ValueError):
    pass


class RateLimitedLog:
    """At most one line per kind per interval, with the count of what was held back."""

    def __init__(self, interval: float, clock: Callable[[], float]) -> None:
        self.interval, self.clock = interval, clock
        self.last: dict[str, float] = {}
        self.held: Counter[str] = Counter()

    def warn(self, kind: str, msg: str, *args: Any) -> None:
        now = self.clock()
        if now - self.last.get(kind, -math.inf) >= self.interval:
            extra = f" ({self.held[kind]} more since last report)" if self.held[kind] else ""
            log.warning(msg + extra, *args)
            self.last[kind] = now
            self.held[kind] = 0
        else:
            self.held[kind] += 1


class Daemon:
    def __init__(self, bus: can.BusABC, cfg: DaemonConfig, *,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 on_state: Callable[[int, str], None] | None = None,
                 on_healthy_cycle: Callable[[], None] | None = None,
                 reload: Callable[[], DaemonConfig | None] | None = None,
                 keep_all: bool = False) -> None:
        self.bus = bus
        self.cfg = cfg
        self.clock = clock
        self.proto = Protocol(node_id=cfg.bus.node_id)
        self.ids = self.proto.ids
        self.period = 1.0 / cfg.loop.rate_hz
        self.sched = Deadlines(self.period, clock, sleep)
        self.ctrl = config.make_controller(cfg)
        self.ref_of = trajectory.make(cfg.trajectory)
        self.state = STARTING
        self.fault: str | None = None
        self.on_state = on_state
        self.on_healthy_cycle = on_healthy_cycle
        self.reload = reload
        self.reload_requested = False
        self.reloads: Counter[str] = Counter()
        self.law_state = self.ctrl.initial()
        self.last_current = 0.0
        self.consecutive_missed = 0
        self.consecutive_bad = 0
        self.missed_feedback = 0
        self.last_good: tuple[int, int] | None = None  # (cycle, counts) of the last good sample
        self.cycles = 0
        self.bad_frames: Counter[str] = Counter()
        self.faults: Counter[str] = Counter()
        self.drive_state: dict[str, float] = {}
        self.latency = Histogram()
        self.warn = RateLimitedLog(cfg.loop.warn_interval_s, clock)
        self.send_errors = 0
        keep = None if keep_all else int(cfg.keep_seconds * cfg.loop.rate_hz)
        self.recorder = Recorder(maxlen=keep)
        self.k_enable = 0
        self.stop_requested = False
        self._codec = {n: self.proto[n] for n in self.proto.messages}
        self._drive_encoder_code = next(  # from the DBC's value table, not a copy of it
            k for k, v in self.proto["DriveStatus"].by_name["FaultCode"].choices.items()
            if v == "EncoderError")
        self._next_status = 0.0
        self.realtime: dict[str, str] = {}

    # -- configuration --------------------------------------------------------------------
    def apply_reload(self) -> None:
        """At a cycle boundary: new gains from the reload callback, adaptation state kept."""
        self.reload_requested = False
        new = self.reload() if self.reload is not None else None
        if new is None:
            self.reloads["rejected"] += 1
            return
        try:
            changed = reload_changes(self.cfg, new)
        except ReloadError as exc:
            self.reloads["rejected"] += 1
            log.error("reload rejected, running on the old configuration: %s", exc)
            return
        self.cfg = new
        self.ctrl = config.make_controller(new)
        self.reloads["applied"] += 1
        log.info("reload applied at cycle %d: %s (adaptation state kept)", self.sched.k,
                 ", ".join(changed) or "no change")

    # -- state ----------------------------------------------------------------------------
    def _set_state(self, state: int) -> None:
        if state != self.state:
            self.state = state
            log.info("state %s%s", STATE_NAMES[state], f" ({self.fault})" if self.fault else "")
            if self.on_state is not None:
                self.on_state(state, STATE_NAMES[state])

    def trip(self, kind: str, detail: str) -> None:
        if self.state == FAULT:
            return
        self.fault = kind
        self.faults[kind] += 1
        log.error("fault %s: %s; commanding zero current and disabling the drive", kind, detail)
        self._set_state(FAULT)
        self.send_command(0.0, enable=False)

    # -- frames out -----------------------------------------------------------------------
    def _send(self, name: str, values: dict[str, float]) -> None:
        data = self._codec[name].encode(values)
        try:
            self.bus.send(can.Message(arbitration_id=self.ids[name], data=data,
                                      is_extended_id=False), timeout=self.period)
        except can.CanError as exc:  # e.g. ENOBUFS: counted and survived
            self.send_errors += 1
            self.warn.warn("send", "send %s failed: %s", name, exc)

    def send_command(self, current: float, enable: bool) -> None:
        self._send("CurrentCommand", {"Current": current, "Counter": self.sched.k & 0xFF,
                                      "Enable": int(enable)})

    def send_status(self, now: float) -> None:
        if now < self._next_status:
            return
        self._next_status = now + 1.0 / self.cfg.loop.status_rate_hz
        est = self.ctrl.estimates(self.law_state)
        clip = lambda v: max(-32.767, min(32.767, v)) if math.isfinite(v) else 0.0  # noqa: E731
        self._send("ControllerStatus", {
            "State": self.state, "FaultCode": FAULT_CODES.get(self.fault or "", 0),
            "Overruns": min(self.sched.overruns, 65535),
            "JHat": clip(est.get("J", 0.0)), "TauStHat": clip(est.get("tau_st", 0.0))})

    # -- frames in ------------------------------------------------------------------------
    def _classify(self, msg: can.Message, counter: int) -> dict[str, float] | None:
        """Returns this cycle's feedback; counts and ignores everything unusable."""
        if msg.is_error_frame or msg.is_remote_frame:
            self.bad_frames["error_or_remote"] += 1
            return None
        try:
            name, node, values = self.proto.decode(msg.arbitration_id, bytes(msg.data))
        except FrameError as exc:
            self.bad_frames[exc.kind] += 1
            self.warn.warn(exc.kind, "ignored frame 0x%X: %s", msg.arbitration_id, exc)
            return None
        if node != self.proto.node_id:
            return None  # another axis on the same bus
        if name == "DriveFeedback":
            if values["Counter"] != counter:
                self.bad_frames["stale_counter"] += 1
                return None
            return values
        if name == "DriveStatus":
            self.drive_state = values
            if values["State"] == 2 and self.state == RUNNING:
                # Whichever comes first, heartbeat or feedback bit, names the same fault.
                kind = "EncoderError" if values["FaultCode"] == self._drive_encoder_code else \
                    "DriveFault"
                self.trip(kind, f"drive reports fault code {values['FaultCode']:.0f}")
            return None
        # Sync, CurrentCommand or ControllerStatus with our node id: someone else sent it.
        self.trip("ControllerConflict", f"{name} from another controller on node "
                                        f"{self.proto.node_id}")
        return None

    def await_feedback(self, counter: int,
                       deadline: float) -> tuple[dict[str, float], float] | None:
        while True:
            # Past the deadline, still take what has already arrived: if it was this process
            # that was preempted, the drive's answer is waiting in the socket and is valid.
            remaining = max(0.0, deadline - self.clock())
            try:
                msg = self.bus.recv(timeout=remaining)
            except (can.CanError, OSError) as exc:  # the interface went down or away
                self.trip("BusError", f"receive failed: {exc}")
                return None
            if msg is None:
                return None
            t_rx = self.clock()
            fb = self._classify(msg, counter)
            if self.state == FAULT:
                return None
            if fb is not None:
                return fb, t_rx

    # -- the cycle ------------------------------------------------------------------------
    def cycle(self, now: float) -> None:
        k = self.sched.k
        counter = k & 0xFF
        self._send("Sync", {"Counter": counter})
        got = self.await_feedback(counter, self.sched.due() + self.cfg.loop.feedback_window *
                                  self.period)
        if self.state == WAIT_FEEDBACK:
            if got is None:
                return
            self.k_enable = k
            self._set_state(RUNNING)
        if self.state != RUNNING:
            return
        self.cycles += 1
        if got is None:
            self.missed_feedback += 1
            self.consecutive_missed += 1
            if self.consecutive_missed >= self.cfg.loop.max_missed_feedback:
                self.trip("FeedbackLost", f"{self.consecutive_missed} cycles without feedback")
                return
            self.warn.warn("missed", "no feedback for cycle %d, holding %.3f A", counter,
                           self.last_current)
            self.send_command(self.last_current, enable=True)
            return
        fb, t_rx = got
        self.consecutive_missed = 0
        if not self.plausible(k, fb):
            self.bad_frames["implausible"] += 1
            self.consecutive_bad += 1
            if self.consecutive_bad >= self.cfg.loop.max_missed_feedback:
                self.trip("BadFeedback", f"{self.consecutive_bad} implausible feedbacks in a "
                                         "row")
                return
            self.warn.warn("implausible", "implausible feedback in cycle %d (position %d, "
                           "velocity %.3f), holding %.3f A", counter, int(fb["Position"]),
                           fb["Velocity"], self.last_current)
            self.send_command(self.last_current, enable=True)
            return
        self.consecutive_bad = 0
        self.last_good = (k, int(fb["Position"]))
        if fb["EncoderError"]:  # the more specific of the two bits the drive sets together
            self.trip("EncoderError", "drive reports an encoder error")
            return
        if fb["Fault"]:
            self.trip("DriveFault", "feedback carries the drive's fault bit")
            return
        t = (k - self.k_enable) * self.period
        q = position_from_counts(int(fb["Position"]), self.cfg.counts_per_rev)
        qdot = fb["Velocity"]
        ref = self.ref_of(t)
        out = self.ctrl.step(self.law_state, t, q, qdot, ref)
        est = self.ctrl.estimates(out.state)
        if not (math.isfinite(out.current) and all(map(math.isfinite, est.values()))):
            self.trip("NonFinite", f"law produced current {out.current}, estimates {est}")
            return
        self.law_state = out.state
        self.send_command(out.current, enable=True)
        self.latency.add((self.clock() - t_rx) * 1e6)
        self.last_current = out.current
        nan = math.nan
        self.recorder.add((t, ref.q, ref.v, q, qdot, out.current, out.e, out.r, out.rho,
                           est.get("J", nan), est.get("B_plus_kvis", nan),
                           est.get("tau_st", nan), est.get("psi1", nan), est.get("psi2", nan),
                           est.get("psi3", nan), est.get("psi4", nan), float(out.stuck),
                           float(out.saturated), nan, nan, nan, nan))
        if self.on_healthy_cycle is not None:
            self.on_healthy_cycle()

    def plausible(self, k: int, fb: dict[str, float]) -> bool:
        vmax = self.cfg.max_velocity
        if abs(fb["Velocity"]) > vmax:
            return False
        if self.last_good is None:
            return True
        k0, c0 = self.last_good
        # Two counts of slack: quantisation at both ends.
        reach = vmax * (k - k0) * self.period * self.cfg.counts_per_rev / (2 * math.pi) + 2
        return abs(int(fb["Position"]) - c0) <= reach

    def warm_up(self) -> None:
        """Run the per-cycle code once before the first deadline, results discarded.

        A first call pays for page faults and lazy set-up: in the emulated CI guest the first
        law step took 11 ms against 0.5 ms for the next ones, enough to miss five deadlines.
        """
        state = self.ctrl.initial()
        for k in range(20):
            ref = self.ref_of(k * self.period)
            state = self.ctrl.step(state, k * self.period, ref.q, ref.v, ref).state
            self.ctrl.estimates(state)
        for codec in self._codec.values():
            zero = {s.name: min(max(0.0, s.minimum if s.minimum is not None else 0.0),
                                s.maximum if s.maximum is not None else 0.0)
                    for s in codec.signals}
            codec.decode(codec.encode(zero))

    def run(self, duration: float | None = None,
            should_stop: Callable[[], bool] = lambda: False) -> int:
        """Run until stopped, ``duration`` seconds of Running, or a fault. Returns the exit code."""
        self.warm_up()
        freeze_heap()
        self.send_command(0.0, enable=False)  # output off, and clear a fault latched earlier
        self._set_state(WAIT_FEEDBACK)
        self.sched.start()
        t_begin = self.clock()
        try:
            while not (self.stop_requested or should_stop()):
                if self.reload_requested:
                    self.apply_reload()
                now = self.sched.wait()
                self.cycle(now)
                self.send_status(now)
                if self.state == FAULT:
                    break
                if self.state == WAIT_FEEDBACK and now - t_begin > self.cfg.loop.startup_timeout_s:
                    raise StartupError(f"no valid DriveFeedback from node {self.proto.node_id} "
                                       f"in {self.cfg.loop.startup_timeout_s:g} s")
                if duration is not None and self.state == RUNNING and \
                        (self.sched.k - self.k_enable) * self.period >= duration:
                    break
                if self.sched.finish():
                    self.warn.warn("overrun", "overrun: %d cycles so far, %d slots skipped",
                                   self.sched.overruns, self.sched.skipped)
        finally:
            self.shutdown()
        return 1 if self.state == FAULT else 0

    def shutdown(self) -> None:
        """Zero current and disable, whatever ended the run."""
        self.send_command(0.0, enable=False)
        if self.state != FAULT:
            self._set_state(STOPPED)
        self._next_status = 0.0
        self.send_status(self.clock())

    def summary(self) -> dict[str, Any]:
        cols = self.recorder.columns() if len(self.recorder) else {c: [] for c in COLUMNS}
        out: dict[str, Any] = record_summary(cols, self.period) if len(self.recorder) else {}
        out.pop("stuck_time_s", None)
        out.update({
            "cycles": self.cycles, "overruns": self.sched.overruns,
            "skipped_slots": self.sched.skipped, "missed_feedback": self.missed_feedback,
            "latency_us": self.latency.summary(),
            "period_jitter_us": self.sched.jitter.summary(),
            "wake_lateness_us": self.sched.lateness.summary(),
            "faults": dict(self.faults), "bad_frames": dict(self.bad_frames),
            "send_errors": self.send_errors, "state": STATE_NAMES[self.state],
            "fault": self.fault, "rate_hz": self.cfg.loop.rate_hz,
            "drive_status": self.drive_state, "realtime": self.realtime,
            "cpu_s": time.process_time(), "reloads": dict(self.reloads),
        })
        return out
