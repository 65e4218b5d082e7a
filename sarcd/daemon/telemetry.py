"""The controller's telemetry frames (ControllerTelemetry, ControllerEffort): per axis, at the
status rate, in every drive profile. The daemon sends them itself, beside the link's
heartbeat, so an observer (sarcdump --top) sees the same figures whatever the drive speaks.

``PeriodFigures`` is pure: it accumulates one axis's law steps between two status frames and
hands out the period's figures; a period without a law step repeats the previous figures.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import can

from sarcd.frames.native import STATUS, TELEMETRY, MessageCodec, Protocol
from sarcd.link.base import FrameSpec

Warn = Callable[..., None]


class PeriodFigures:
    """One axis's tracking error and current over the law steps of one status period."""

    def __init__(self) -> None:
        self._n = 0
        self._e2 = 0.0
        self._i2 = 0.0
        self._ipeak = 0.0
        self.last = {"ErrorRms": 0.0, "CurrentRms": 0.0, "CurrentPeak": 0.0}

    def add(self, e: float, current: float) -> None:
        self._n += 1
        self._e2 += e * e
        self._i2 += current * current
        self._ipeak = max(self._ipeak, abs(current))

    def take(self) -> dict[str, float]:
        """The period's figures (or the previous period's, if it had no step); starts anew."""
        if self._n:
            self.last = {"ErrorRms": math.sqrt(self._e2 / self._n),
                         "CurrentRms": math.sqrt(self._i2 / self._n),
                         "CurrentPeak": self._ipeak}
        self._n, self._e2, self._i2, self._ipeak = 0, 0.0, 0.0, 0.0
        return self.last


class LoopRate:
    """Cycles run per second over a status period, from the scheduler's slot counts: the
    nominal rate times the slots run over the slots that passed (skipped ones included)."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self._k = 0
        self._skipped = 0
        self.last = 0.0

    def take(self, k: int, skipped: int) -> float:
        passed = k - self._k
        if passed > 0:
            self.last = self.rate_hz * (passed - (skipped - self._skipped)) / passed
        self._k, self._skipped = k, skipped
        return self.last


def telemetry_frames(proto: Protocol, nodes: Sequence[int], status_rate_hz: float,
                     with_status: bool = False) -> list[FrameSpec]:
    """Both frames of every axis at the status rate (ControllerStatus too ``with_status``), for
    the bus-load check. Sent, not received: they stay out of the receive filters."""
    names = (STATUS, *TELEMETRY) if with_status else TELEMETRY
    return [FrameSpec(proto[name].frame_id(n), proto[name].length, rate_hz=status_rate_hz,
                      rx=False) for n in nodes for name in names]


def clipped(codec: MessageCodec, values: Mapping[str, float]) -> dict[str, float]:
    """Each value within its signal's DBC range (a non-finite one as 0)."""
    out = {}
    for s in codec.signals:
        v = values.get(s.name, 0.0)
        v = v if math.isfinite(v) else 0.0
        lo = s.minimum if s.minimum is not None else v
        hi = s.maximum if s.maximum is not None else v
        out[s.name] = min(max(v, lo), hi)
    return out


class TelemetrySender:
    """Encodes and sends both frames of one axis; a failed send is counted and survived."""

    def __init__(self, bus: can.BusABC, send_timeout: float, warn: Warn,
                 proto: Protocol | None = None, with_status: bool = False) -> None:
        self.bus, self.send_timeout, self.warn = bus, send_timeout, warn
        proto = proto or Protocol()
        self._codec = {name: proto[name] for name in TELEMETRY}
        self._status = proto[STATUS] if with_status else None
        if self._status is not None:
            self._status.encode(clipped(self._status, {}))
        self.send_errors = 0
        for codec in self._codec.values():  # the first call pays for lazy set-up: not in a cycle
            codec.encode(clipped(codec, {}))

    def send(self, node: int, rate_hz: float, missed: int, figures: Mapping[str, float],
             estimates: Mapping[str, float], rho: float) -> None:
        values = {"CycleRate": rate_hz, "MissedFeedback": missed, **figures,
                  "Bk_hat": estimates.get("Bk_hat", 0.0), "rho_hat": rho}
        for codec in self._codec.values():
            self._send(node, codec, values)

    def status(self, node: int, state: int, fault: int, overruns: int,
               estimates: Mapping[str, float]) -> None:
        """ControllerStatus, when the link has no heartbeat of its own to carry it."""
        if self._status is not None:
            self._send(node, self._status, {
                "State": state, "FaultCode": fault, "Overruns": overruns,
                "J_hat": estimates.get("J_hat", 0.0),
                "tau_st_hat": estimates.get("tau_st_hat", 0.0)})

    def _send(self, node: int, codec: MessageCodec, values: Mapping[str, float]) -> None:
        data = codec.encode(clipped(codec, values))
        try:
            self.bus.send(can.Message(arbitration_id=codec.frame_id(node), data=data,
                                      is_extended_id=False), timeout=self.send_timeout)
        except can.CanError as exc:
            self.send_errors += 1
            self.warn("send", "send %s failed: %s", codec.name, exc)
