"""The live view's model (sarcdump --top): every node seen on the bus, from decoded frames.

Fed one decoded frame at a time with its timestamp, ``TopModel.snapshot(now)`` gives a dict of
plain values: per node the controller's state, fault and telemetry (ControllerStatus,
ControllerTelemetry, ControllerEffort), the drive's state and fault (DriveStatus), and per
message its count, its rate and period jitter over the last ``window`` seconds, and the time
since it was last seen; for the bus, its load (exact frame bits, busstats.frame_bits) and
frames per second over the same window. No clock and no I/O: ``now`` is the caller's (wall
time on a live bus, the log's time in a replay), so a recorded log gives the same snapshots
at any replay speed.

A message is stale when it has not been seen for ``STALE_PERIODS`` of its own period; a node
whose newest frame is older than ``vanish_after`` is vanished, and kept in the table as such.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sarcd.inspect.busstats import frame_bits
from sarcd.inspect.decode import Decoded

STALE_PERIODS = 3.0  # a message missing for this many of its periods is stale
BUS = 0  # the node field of a frame for every node (Sync): shown with the bus, not as a row


@dataclass
class _Stream:
    """One message of one node: its frames' times in the window, and its latest values."""

    times: deque[float] = field(default_factory=deque)
    count: int = 0
    last_seen: float = -math.inf
    period: float | None = None  # the median period, from the last window that had one
    values: dict[str, float] = field(default_factory=dict)
    labels: dict[str, str] = field(default_factory=dict)

    def add(self, t: float, d: Decoded) -> None:
        self.times.append(t)
        self.count += 1
        self.last_seen = max(self.last_seen, t)
        self.values, self.labels = d.values, d.labels

    def report(self, now: float, window: float) -> dict[str, Any]:
        while self.times and self.times[0] < now - window:
            self.times.popleft()
        rate = jitter = None
        if len(self.times) > 1 and self.times[-1] > self.times[0]:
            rate = (len(self.times) - 1) / (self.times[-1] - self.times[0])
            periods = np.diff(np.asarray(self.times))
            self.period = float(np.median(periods))
            jitter = float(np.percentile(np.abs(periods - self.period), 99)) * 1e6
        age = now - self.last_seen
        return {"count": self.count, "rate_hz": rate, "jitter_us_p99": jitter, "age_s": age,
                "stale": self.period is not None and age > STALE_PERIODS * self.period}


def _label(s: _Stream | None, name: str) -> str | None:
    if s is None or name not in s.values:
        return None
    return s.labels.get(name, str(s.values[name]))


class TopModel:
    def __init__(self, bitrate: int = 1_000_000, window: float = 2.0,
                 vanish_after: float = 2.0) -> None:
        self.bitrate, self.window, self.vanish_after = bitrate, window, vanish_after
        self.nodes: dict[int, dict[str, _Stream]] = {}
        self.bus_streams: dict[str, _Stream] = {}
        self.frames: deque[tuple[float, int]] = deque()  # (time, bits) in the window
        self.total = 0
        self.first: float | None = None
        self.bad_frames: Counter[str] = Counter()

    def add(self, d: Decoded) -> None:
        t = d.msg.timestamp
        self.first = t if self.first is None else min(self.first, t)
        self.frames.append((t, frame_bits(d.msg)))
        self.total += 1
        if d.error is not None:
            self.bad_frames[d.error] += 1
            return
        streams = self.bus_streams if d.node == BUS else self.nodes.setdefault(d.node, {})
        streams.setdefault(d.name, _Stream()).add(t, d)

    def snapshot(self, now: float) -> dict[str, Any]:
        while self.frames and self.frames[0][0] < now - self.window:
            self.frames.popleft()
        span = min(self.window, now - self.first) if self.first is not None else 0.0
        bits = sum(b for _, b in self.frames)
        return {
            "t": now, "window_s": self.window,
            "nodes": {str(n): self._node(n, now) for n in sorted(self.nodes)},
            "bus": {"frames": self.total, "bitrate": self.bitrate,
                    "frames_per_s": len(self.frames) / span if span > 0 else None,
                    "bus_load_pct": 100.0 * bits / (span * self.bitrate) if span > 0 else None,
                    "bad_frames": dict(self.bad_frames),
                    "messages": {k: s.report(now, self.window)
                                 for k, s in sorted(self.bus_streams.items())}}}

    def _node(self, node: int, now: float) -> dict[str, Any]:
        streams = self.nodes[node]
        msgs = {k: s.report(now, self.window) for k, s in sorted(streams.items())}
        age = now - max(s.last_seen for s in streams.values())
        cs, tel, eff, ds = (streams.get(k) for k in ("ControllerStatus", "ControllerTelemetry",
                                                       "ControllerEffort", "DriveStatus"))

        def value(s: _Stream | None, name: str) -> float | None:
            return s.values.get(name) if s is not None else None

        return {
            "node": node, "age_s": age,
            "vanished": age > self.vanish_after,
            "stale": sorted(k for k, m in msgs.items() if m["stale"]),
            "controller": {"state": _label(cs, "State"), "fault": _label(cs, "FaultCode"),
                           "overruns": value(cs, "Overruns"), "J_hat": value(cs, "J_hat"),
                           "tau_st_hat": value(cs, "tau_st_hat")},
            "loop": {"rate_hz": value(tel, "CycleRate"),
                     "missed_feedback": value(tel, "MissedFeedback"),
                     "rms_error": value(tel, "ErrorRms"),
                     "current_rms": value(eff, "CurrentRms"),
                     "current_peak": value(eff, "CurrentPeak"),
                     "Bk_hat": value(eff, "Bk_hat"), "rho_hat": value(eff, "rho_hat")},
            "drive": {"state": _label(ds, "State"), "fault": _label(ds, "FaultCode"),
                      "current": value(ds, "MeasuredCurrent")},
            "messages": msgs}
