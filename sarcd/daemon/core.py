"""The control cycle and its safety state machine, for every axis on the bus.

Each cycle (ros2_control's read/update/write): the link starts the cycle and collects every
node's sample, until a deadline inside the cycle -> every axis updates -> the link sends every
node's command. Pipelined (``loop.pipelined``), the request that starts a cycle goes out at
the end of the one before, after its commands, so the drives answer while the daemon sleeps.
A missing sample holds that axis's last command; ``max_missed_feedback`` in a row, a drive
fault, a second controller, or a non-finite value on ANY axis trips a fault: every axis zero
current and disabled in that same cycle, run ended (exit 1; the unit stays down until an
operator restarts it). So does any
exception the cycle or the bring-up raises (BusError for python-can's, InternalError for the
rest: a bug stops the machine, it does not leave a drive on its last current), and
``max_missed_feedback`` cycles in a row whose commands did not all go out. A disarm whose
frames do not all go out is tried again; if they still do not, the run ends in a fault.

States (ControllerState): Starting -> WaitFeedback -> Running -> Fault | Stopped.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import can

from sarcd.control import Controller
from sarcd.daemon.axis import Axis, AxisFaultError
from sarcd.daemon.loop import Deadlines, Histogram, RateLimitedLog
from sarcd.daemon.settings import (
    DaemonConfig,
    ReloadError,
    axes_of,
    bus_load_pct,
    check,
    reload_changes,
)
from sarcd.daemon.telemetry import LoopRate, TelemetrySender
from sarcd.frames.states import ControllerFault, ControllerState
from sarcd.host.rt import freeze_heap
from sarcd.link.base import Link, LinkError, Sample
from sarcd.link.profiles import make_link
from sarcd.results.record import Recorder

log = logging.getLogger("sarcd")

# A disarm whose frames did not all go out (a full transmit queue: ENOBUFS) is tried again
# this many times in all, this far apart, before the run is told the drives may still be on.
DISARM_TRIES = 3
DISARM_RETRY_S = 0.002

STARTING, WAIT_FEEDBACK, RUNNING, FAULT, STOPPED = tuple(ControllerState)
STATE_NAMES = {s: s.name for s in ControllerState}

__all__ = ["FAULT", "RUNNING", "STATE_NAMES", "Daemon", "DaemonConfig", "StartupError",
           "bus_load_pct", "check"]


class StartupError(RuntimeError):
    pass


class Daemon:
    def __init__(self, bus: can.BusABC, cfg: DaemonConfig, *,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 on_state: Callable[[int, str], None] | None = None,
                 on_healthy_cycle: Callable[[], None] | None = None,
                 reload: Callable[[], DaemonConfig | None] | None = None,
                 keep_all: bool = False, link: Link | None = None) -> None:
        self.bus = bus
        self.cfg = cfg
        self.clock = clock
        self.sleep = sleep
        self.period = 1.0 / cfg.loop.rate_hz
        self.sched = Deadlines(self.period, clock, sleep)
        self.warn = RateLimitedLog(cfg.loop.warn_interval_s, clock, log)
        keep = None if keep_all else int(cfg.keep_seconds * cfg.loop.rate_hz)
        self.axes = [Axis(a, self.period, cfg.loop.max_missed_feedback, keep, self.warn.warn)
                     for a in axes_of(cfg)]
        self.link = link or make_link(
            cfg.link, bus, {a.node: a.cfg.counts_per_rev for a in self.axes}, self.period,
            cfg.loop.status_rate_hz, clock=clock, warn=self.warn.warn)
        self.telemetry = TelemetrySender(bus, self.period, self.warn.warn,
                                         with_status=not self.link.SENDS_STATUS)
        self.loop_rate = LoopRate(cfg.loop.rate_hz)
        self.state = STARTING
        self.fault: str | None = None
        self.fault_node: int | None = None  # the axis that tripped; None: the whole bus
        self.fault_detail: str | None = None  # what the link or the axis said of it
        self.disarm_failed = False  # some disarm frame never went out, even when tried again
        self._unsent_cycles = 0  # cycles in a row with a command that did not go out
        self.on_state = on_state
        self.on_healthy_cycle = on_healthy_cycle
        self.reload = reload
        self.reload_requested = False
        self.reloads: Counter[str] = Counter()
        self.cycles = 0
        self.faults: Counter[str] = Counter()
        self.latency = Histogram()
        self.sample_age = Histogram()  # the request a sample answers -> its command sent
        self._pending: float | None = None  # when the request not yet collected went out
        self.k_enable = 0
        self.stop_requested = False
        self._waiting_for: list[int] = [a.node for a in self.axes]
        self._next_status = 0.0
        self.realtime: dict[str, str] = {}
        self.cpu_loop_s = 0.0  # the process's CPU time over the loop, start-up excluded

    # -- the first axis, as the single-axis daemon always named it --------------------------
    @property
    def ctrl(self) -> Controller:
        return self.axes[0].ctrl

    @ctrl.setter
    def ctrl(self, value: Controller) -> None:
        self.axes[0].ctrl = value

    @property
    def law_state(self) -> Any:
        return self.axes[0].law_state

    @property
    def consecutive_missed(self) -> int:
        return self.axes[0].consecutive_missed

    @property
    def recorder(self) -> Recorder:
        return self.axes[0].recorder

    def axis(self, node: int) -> Axis:
        return next(a for a in self.axes if a.node == node)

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
        for axis, acfg in zip(self.axes, axes_of(new), strict=True):
            axis.reconfigure(acfg)
        self.reloads["applied"] += 1
        log.info("reload applied at cycle %d: %s (adaptation state kept)", self.sched.k,
                 ", ".join(changed) or "no change")

    # -- state ----------------------------------------------------------------------------
    def _set_state(self, state: ControllerState) -> None:
        if state != self.state:
            self.state = state
            log.info("state %s%s", state.name, f" ({self.fault})" if self.fault else "")
            if self.on_state is not None:
                self.on_state(state, state.name)

    def trip(self, kind: str, detail: str, node: int | None = None) -> None:
        """Every axis to zero current and disabled, now; the run ends."""
        if self.state == FAULT:
            return
        self.fault, self.fault_node, self.fault_detail = kind, node, detail
        self.faults[kind] += 1
        for axis in self.axes:
            if axis.node == node:
                axis.fault = kind
        where = "" if node is None or len(self.axes) == 1 else f" on node {node}"
        log.error("fault %s%s: %s; commanding zero current and disabling every drive", kind,
                  where, detail)
        self._set_state(FAULT)
        self._disarm()

    def _trip_on(self, exc: Exception) -> None:
        """Trip on an exception from the link or from our own code, naming it."""
        if self.state == FAULT:  # the drives are off already; what came after is still told
            log.error("after the fault: %s: %s", type(exc).__name__, exc)
            return
        if isinstance(exc, LinkError):
            self.trip(exc.kind, exc.detail, exc.node)
        elif isinstance(exc, can.CanError):
            self.trip("BusError", f"{type(exc).__name__}: {exc}")
        else:  # a bug: its traceback is what will find it
            log.error("unexpected error in the loop", exc_info=exc)
            self.trip("InternalError", f"{type(exc).__name__}: {exc}")

    def _disarm(self) -> bool:
        """The link's disarm, tried again while frames of it fail to go out; False (and
        ``disarm_failed``) if they never all did: then only the drives' own watchdogs stop
        them."""
        for attempt in range(DISARM_TRIES):
            before = self.link.send_errors
            self.link.disarm()
            if self.link.send_errors == before:
                self.disarm_failed = False  # this one went out whole: the drives are off
                return True
            if attempt + 1 < DISARM_TRIES:
                self.sleep(DISARM_RETRY_S)
        self.disarm_failed = True
        log.error("disarm: frames still not sent after %d tries (%d send errors in all); the "
                  "drives may still be enabled until their own command watchdogs stop them",
                  DISARM_TRIES, self.link.send_errors)
        return False

    def send_status(self, now: float) -> None:
        if now < self._next_status:
            return
        self._next_status = now + 1.0 / self.cfg.loop.status_rate_hz
        # A profile's own fault kinds (HeartbeatLost, DriveNmt, ...) have no code of their own
        # in the DBC: they are the drive's.
        code = ControllerFault.__members__.get(self.fault, ControllerFault.DriveFault) \
            if self.fault else ControllerFault.NoFault
        rate = self.loop_rate.take(self.sched.k, self.sched.skipped)
        for axis in self.axes:
            est = axis.ctrl.estimates(axis.law_state)
            self.link.heartbeat(axis.node, self.state, code, self.sched.overruns, est)
            self.telemetry.status(axis.node, self.state, code, self.sched.overruns, est)
            self.telemetry.send(axis.node, rate, axis.missed_feedback, axis.period_figures.take(),
                                est, axis.rho)

    # -- the cycle ------------------------------------------------------------------------
    def _request(self, k: int) -> float:
        """Start cycle k on the bus (its Sync, SYNC or RTR requests); returns when (taken
        before it, so that a preemption during the send makes its answers look older, never
        younger)."""
        t = self.clock()
        self.link.start_cycle(k)
        return t

    def cycle(self, now: float) -> None:
        k = self.sched.k
        pending, self._pending = self._pending, None
        window = self.cfg.loop.feedback_window * self.period
        requested: float | None
        if pending is None:  # unpipelined, or the first cycle
            # The window counts from the request, not from the slot's due time: a cycle
            # that woke late still gives the drives all of it instead of reading "missed"
            # from drives that had no time to answer.
            requested = self._request(k)
            samples = self.link.collect(requested + window)
        elif now - pending <= self.period + window:
            # The request went out at the end of the last cycle: take what has come,
            # never wait (a wait would put the next request late, and its answer too).
            requested, samples = pending, self.link.collect(now)
        else:
            # Woken late (a stall): its answers were sampled before the stall, and a law
            # fed them would act on where the motor was. The cycle holds, as on a miss;
            # what has come is still read, for the faults and conflicts it may carry.
            if self._trip_on_reported_fault(self.link.collect(now)):
                return
            requested, samples = None, {}
        self._update(k, samples, requested)
        if self.cfg.loop.pipelined and self.state != FAULT:
            self._pending = self._request(k + 1)
        # The bookkeeping once the cycle's frames are out. A cycle that tripped sent no
        # command from its law steps (the disarm's zero went instead): no row claims one.
        # One that raised never gets here: the run ends on it.
        for axis in self.axes:
            axis.book(sent=self.state != FAULT)

    def _trip_on_reported_fault(self, samples: dict[int, Sample]) -> bool:
        """Trip on the first fault a drive reports in samples no axis will use; True if so."""
        for node, sample in samples.items():
            if sample.fault is not None:
                self.trip(*sample.fault, node)
                return True
        return False

    def _update(self, k: int, samples: dict[int, Sample], requested_at: float | None) -> None:
        """Cycle k with the samples answering the request sent at ``requested_at`` (None:
        none to use): update every axis, command every node."""
        if self.state == WAIT_FEEDBACK:
            # A drive that answers with its fault bit while another is still silent is a fault
            # now, not a start-up timeout later that names only the silent one.
            if self._trip_on_reported_fault(samples):
                return
            self._waiting_for = [a.node for a in self.axes if a.node not in samples]
            if self._waiting_for:
                return
            self.k_enable = k
            self._set_state(RUNNING)
        if self.state != RUNNING:
            return
        self.cycles += 1
        t = (k - self.k_enable) * self.period
        commands: list[tuple[Axis, float, Sample | None]] = []
        for axis in self.axes:
            sample = samples.get(axis.node)
            try:
                current, fresh = axis.update(k, t, sample)
            except AxisFaultError as exc:
                self.trip(exc.kind, exc.detail, axis.node)
                return
            commands.append((axis, current, sample if fresh else None))
        errors = self.link.send_errors
        for axis, current, _ in commands:
            self.link.command(axis.node, current, True)
        sent = self.clock()
        if self.link.send_errors != errors:
            # A drive whose command did not go out holds the last one, as on a miss.
            self._unsent_cycles += 1
            if self._unsent_cycles >= self.cfg.loop.max_missed_feedback:
                self.trip("BusError", f"{self._unsent_cycles} cycles in a row with a command "
                          f"that was not sent ({self.link.send_errors} send errors in all)")
                return
        else:
            self._unsent_cycles = 0
        healthy = True
        for axis, _, sample in commands:
            if sample is None:
                healthy = False
                continue
            latency = (sent - sample.t_rx) * 1e6
            axis.latency.add(latency)
            self.latency.add(latency)
        if healthy and requested_at is not None:
            self.sample_age.add((sent - requested_at) * 1e6)
        if healthy and self.on_healthy_cycle is not None:
            self.on_healthy_cycle()

    def warm_up(self) -> None:
        """Run the per-cycle law code once before the first deadline, results discarded."""
        for axis in self.axes:
            axis.warm_up()

    def run(self, duration: float | None = None,
            should_stop: Callable[[], bool] = lambda: False) -> int:
        """Run until stopped, ``duration`` seconds of Running, or a fault. Returns the exit code."""
        self.warm_up()
        freeze_heap()
        try:
            self.link.arm(self.cfg.loop.startup_timeout_s)
        except Exception as exc:  # a refusal during bring-up is the drive's fault
            self._trip_on(exc)
            self.shutdown()
            return 1
        self._set_state(WAIT_FEEDBACK)
        self._pending = None
        self.sched.start()
        t_begin = self.clock()
        cpu_begin = time.process_time()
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
                    nodes = self._waiting_for
                    detail = (f"no valid DriveFeedback from node{'s' if len(nodes) > 1 else ''} "
                              f"{', '.join(map(str, nodes))} in "
                              f"{self.cfg.loop.startup_timeout_s:g} s")
                    self.trip("FeedbackLost", detail, nodes[0] if len(nodes) == 1 else None)
                    raise StartupError(detail)
                if duration is not None and self.state == RUNNING and \
                        (self.sched.k - self.k_enable) * self.period >= duration:
                    break
                if self.sched.finish():
                    self.warn.warn("overrun", "overrun: %d cycles so far, %d slots skipped",
                                   self.sched.overruns, self.sched.skipped)
        except StartupError:
            raise
        except Exception as exc:  # a LinkError from the cycle, python-can's, or a bug
            self._trip_on(exc)
        finally:
            self.cpu_loop_s = time.process_time() - cpu_begin
            self.shutdown()
        return 1 if self.state == FAULT or self.disarm_failed else 0

    def shutdown(self) -> None:
        """Zero current and disable, whatever ended the run."""
        if not self._disarm() and self.state != FAULT:
            self.fault, self.fault_detail = "BusError", "disarm frames not sent"
            self.faults["BusError"] += 1
            self._set_state(FAULT)
        if self.state != FAULT:
            self._set_state(STOPPED)
        self._next_status = 0.0
        try:
            self.send_status(self.clock())
        except Exception as exc:  # the drives are off: the last status is news, not safety
            log.error("final status not sent: %s: %s", type(exc).__name__, exc)

    def summary(self) -> dict[str, Any]:
        """The loop-wide figures, each axis's under ``axes`` (keyed by node id); with one axis,
        its figures also at the top level, as the single-axis daemon always wrote them."""
        per_axis = {str(a.node): a.summary() for a in self.axes}
        bad = Counter(self.link.bad_frames)
        for a in self.axes:
            bad.update(a.bad_frames)
        out: dict[str, Any] = {}
        if len(self.axes) == 1:
            out.update({k: v for k, v in per_axis[str(self.axes[0].node)].items()
                        if k not in ("node_id", "controller", "fault", "cycles")})
        out.update({
            "cycles": self.cycles, "overruns": self.sched.overruns,
            "skipped_slots": self.sched.skipped,
            "missed_feedback": sum(a.missed_feedback for a in self.axes),
            "latency_us": self.latency.summary(),
            "sample_age_us": self.sample_age.summary(), "pipelined": self.cfg.loop.pipelined,
            "period_jitter_us": self.sched.jitter.summary(),
            "wake_lateness_us": self.sched.lateness.summary(),
            "faults": dict(self.faults), "bad_frames": dict(bad),
            "send_errors": self.link.send_errors + self.telemetry.send_errors,
            "state": STATE_NAMES[self.state],
            "fault": self.fault, "fault_node": self.fault_node,
            "fault_detail": self.fault_detail, "disarm_failed": self.disarm_failed,
            "rate_hz": self.cfg.loop.rate_hz,
            "drive_status": self.link.drive_status.get(self.axes[0].node, {})
            if len(self.axes) == 1 else {str(n): v for n, v in self.link.drive_status.items()},
            "realtime": self.realtime, "cpu_s": time.process_time(),
            "cpu_loop_s": self.cpu_loop_s,
            "reloads": dict(self.reloads), "axes": per_axis,
        })
        return out

