"""One axis: its law, reference, feedback checks, safety counters, record and summary.

``update`` turns the cycle's sample (or its absence) into this cycle's current, or raises
AxisFaultError; the daemon then stops every axis. No bus, no clock: the link and the loop do that.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from typing import Any

from sarcd import config
from sarcd.control import Controller, trajectory
from sarcd.daemon.loop import Histogram
from sarcd.daemon.settings import AxisConfig
from sarcd.daemon.telemetry import PeriodFigures
from sarcd.daemon.velocity_check import VelocityCheck
from sarcd.link.base import Sample
from sarcd.results.metrics import summary as record_summary
from sarcd.results.record import Recorder, row

Warn = Callable[..., None]


class AxisFaultError(Exception):
    def __init__(self, kind: str, detail: str) -> None:
        self.kind, self.detail = kind, detail
        super().__init__(f"{kind}: {detail}")


# The drive sees sarcd's first Enable 1 after the first cycle's law step; its feedback shows
# it from the next Sync, a cycle later with a profile that applies a command at the next Sync.
ENABLE_GRACE = 2


class Axis:
    def __init__(self, cfg: AxisConfig, period: float, max_missed: int, keep: int | None,
                 warn: Warn) -> None:
        self.cfg = cfg
        self.node = cfg.node_id
        self.period = period
        self.max_missed = max_missed
        self.warn = warn
        self.ctrl: Controller = config.make_controller(cfg)
        self.ref_of = trajectory.make(cfg.trajectory)
        self.law_state = self.ctrl.initial()
        self.last_current = 0.0
        self.consecutive_missed = 0
        self.consecutive_bad = 0
        self.consecutive_disabled = 0
        self.missed_feedback = 0
        self.last_good: tuple[int, float] | None = None  # (cycle, q) of the last good sample
        self.cycles = 0
        self.bad_frames: Counter[str] = Counter()
        self.fault: str | None = None
        self.latency = Histogram()
        self.recorder = Recorder(maxlen=keep)
        self.period_figures = PeriodFigures()  # for the telemetry frames
        self.rho = 0.0  # the law's last rho^ (0 for a law without one)
        # Two counts of slack in the position-step test: quantisation at both ends.
        self._slack = 2 * 2 * math.pi / cfg.counts_per_rev
        self.velocity_check = VelocityCheck(period, cfg.counts_per_rev)
        self._unbooked: tuple | None = None  # the last update's row, until book()

    def reconfigure(self, cfg: AxisConfig) -> None:
        """New gains at a cycle boundary; the adaptation state is kept."""
        self.cfg = cfg
        self.ctrl = config.make_controller(cfg)

    def update(self, k: int, t: float, sample: Sample | None) -> tuple[float, bool]:
        """This cycle's current and whether it comes from a fresh law step (else held)."""
        self.cycles += 1
        if sample is None:
            self.missed_feedback += 1
            return self._unusable(k, "missed", "no feedback for cycle %d")
        # A drive that reports a fault is believed first, whatever else its frame says: an
        # encoder fault often comes with a position or velocity that is not plausible.
        if sample.fault is not None:
            raise AxisFaultError(*sample.fault)
        if not self.plausible(k, sample):
            self.bad_frames["implausible"] += 1
            self.consecutive_bad += 1
            return self._unusable(k, "implausible", "implausible feedback in cycle %d "
                                  f"(position {sample.q:.4f} rad, velocity {sample.qdot:.3f} "
                                  "rad/s)")
        self.consecutive_missed = 0
        self.consecutive_bad = 0
        first = self.last_good is None
        self.last_good = (k, sample.q)
        wrong = self.velocity_check.add(k, sample.q, sample.qdot)
        if wrong:
            raise AxisFaultError("BadFeedback", wrong)
        # Disabled with no fault (its own enable input or safe torque off dropped, another
        # tool switched it off): the drive no longer acts on the commands, the loop is open.
        if sample.enabled or self.cycles <= ENABLE_GRACE:
            self.consecutive_disabled = 0
        else:
            self.consecutive_disabled += 1
            if self.consecutive_disabled >= self.max_missed:
                why = f" ({sample.why_disabled})" if sample.why_disabled else ""
                raise AxisFaultError("DriveDisabled", f"the drive reports itself disabled{why}, "
                                     f"with no fault, in {self.consecutive_disabled} cycles in a "
                                     "row of commanding it enabled")
        ref = self.ref_of(t)
        # The step test alone lets a stuck offset through: its reach grows with every slot
        # since the last good sample, held ones and stalls included. Whatever the timing, a
        # position this far from the reference is not to be acted on. The reference is
        # absolute and sarcd does no homing, so an axis left elsewhere by an earlier run stops
        # on its first sample instead of being pulled back at the current limit.
        limit = self.cfg.max_following_error
        if abs(sample.q - ref.q) > limit:
            where = " on its first sample (sarcd does no homing: start the axis within it of " \
                "the reference)" if first else ""
            raise AxisFaultError("FollowingError", f"position {sample.q:.4f} rad is "
                                 f"{sample.q - ref.q:+.4f} rad from the reference {ref.q:.4f} "
                                 f"rad, beyond max_following_error {limit:g} rad{where}")
        out = self.ctrl.step(self.law_state, t, sample.q, sample.qdot, ref)
        est = self.ctrl.estimates(out.state)
        if not (math.isfinite(out.current) and all(map(math.isfinite, est.values()))):
            raise AxisFaultError("NonFinite", f"law produced current {out.current}, "
                                              f"estimates {est}")
        self.law_state = out.state
        self.last_current = out.current
        self._unbooked = (t, ref, sample.q, sample.qdot, out, est)
        return out.current, True

    def book(self, sent: bool = True) -> None:
        """The last update's record row and period figures, once the cycle's commands are
        out (a Recorder.add right after a sleep costs 29 us, bench/cold_ops.py: kept off the
        path from the feedback to the command); with ``sent`` false (the cycle tripped and
        its commands were not sent), dropped."""
        pending, self._unbooked = self._unbooked, None
        if pending is None or not sent:
            return
        t, ref, q, qdot, out, est = pending
        self.recorder.add(row(t, ref, q, qdot, out, est))
        self.period_figures.add(q - ref.q, out.current)  # the summary's error, q - qd
        self.rho = out.rho if math.isfinite(out.rho) else 0.0

    def _unusable(self, k: int, kind: str, what: str) -> tuple[float, bool]:
        """A cycle without a usable sample (none, or an implausible one): hold the last
        current, or trip once ``max_missed`` cycles in a row have had none. Only a usable
        sample resets the count, so misses and implausible samples cannot take turns forever.
        Any implausible one among them makes it BadFeedback: the drive sent wrong data, which
        says more than a late or lost frame does."""
        self.consecutive_missed += 1
        n, bad = self.consecutive_missed, self.consecutive_bad
        if n >= self.max_missed:
            if not bad:
                raise AxisFaultError("FeedbackLost", f"{n} cycles without feedback")
            raise AxisFaultError("BadFeedback", f"{n} implausible feedbacks in a row" if bad == n
                                 else f"{n} cycles without usable feedback, {bad} of them "
                                 "implausible")
        self.warn(f"{kind}{self.node}", f"node %d: {what}, holding %.3f A", self.node,
                  k & 0xFF, self.last_current)
        return self.last_current, False

    def plausible(self, k: int, sample: Sample) -> bool:
        vmax = self.cfg.max_velocity
        if not (abs(sample.qdot) <= vmax and math.isfinite(sample.q)):  # NaN compares False
            return False
        if self.last_good is None:
            return True
        k0, q0 = self.last_good
        return abs(sample.q - q0) <= vmax * (k - k0) * self.period + self._slack

    def warm_up(self) -> None:
        """Run the law once per cycle for a few cycles, results discarded: a first call pays
        for page faults and lazy set-up (11 ms against 0.5 ms in the emulated CI guest)."""
        state = self.ctrl.initial()
        for k in range(20):
            ref = self.ref_of(k * self.period)
            state = self.ctrl.step(state, k * self.period, ref.q, ref.v, ref).state
            self.ctrl.estimates(state)

    def summary(self) -> dict[str, Any]:
        """This axis's figures: the record's error windows and estimates, and its counters."""
        out: dict[str, Any] = record_summary(self.recorder.columns(), self.period) \
            if len(self.recorder) else {}
        out.pop("stuck_time_s", None)
        out.update({"node_id": self.node, "cycles": self.cycles,
                    "missed_feedback": self.missed_feedback,
                    "bad_frames": dict(self.bad_frames), "fault": self.fault,
                    "latency_us": self.latency.summary(),
                    "controller": self.cfg.controller})
        return out
