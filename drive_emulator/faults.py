"""Fault injection: what a bad drive, a bad cable or a bad encoder does to DriveFeedback.

All off by default. Injections happen only while the drive is enabled (the controller is in
closed loop), so that every one of them meets sarcd's loop and can be accounted for; each one
is counted by kind in ``injected``. Times are measured from the first enable.
"""

from __future__ import annotations

import random
from collections import Counter
from dataclasses import dataclass

from sarcd.schema import option

FAULT_KINDS = ("OverCurrent", "EncoderError")


@dataclass(frozen=True)
class FaultConfig:
    seed: int = option(1, doc="random seed of the fractions below (runs are repeatable)")
    drop_fraction: float = option(0.0, ge=0.0, le=1.0,
                                  doc="share of DriveFeedback frames not sent")
    delay_ms: float = option(0.0, unit="ms", ge=0.0, le=1000.0,
                             doc="every DriveFeedback sent this late")
    duplicate_fraction: float = option(0.0, ge=0.0, le=1.0,
                                       doc="share of DriveFeedback frames sent twice")
    reorder_fraction: float = option(0.0, ge=0.0, le=1.0,
                                     doc="share of DriveFeedback frames held back and sent "
                                         "after the next one")
    silent_at_s: float | None = option(None, unit="s", ge=0.0,
                                       doc="stop answering Sync at this time; null = never")
    silent_for_s: float = option(0.0, unit="s", ge=0.0, doc="for this long")
    wrong_length_fraction: float = option(0.0, ge=0.0, le=1.0,
                                          doc="share of cycles with an extra 3-byte "
                                              "DriveFeedback before the real one")
    stale_fraction: float = option(0.0, ge=0.0, le=1.0,
                                   doc="share of cycles with the previous cycle's frame "
                                       "(stale counter) sent again before the real one")
    spike_fraction: float = option(0.0, ge=0.0, le=1.0,
                                   doc="share of frames whose position jumps by spike_counts")
    spike_counts: int = option(100_000, unit="counts", ge=-2**31, le=2**31,
                               doc="size of an encoder spike (2^31: the register's top bit "
                                   "flipped; Position rolls over, so a larger one would wrap)")
    velocity_extreme_fraction: float = option(
        0.0, ge=0.0, le=1.0, doc="share of frames whose velocity is the DBC's extreme "
                                 "(+/-524.287 rad/s, what a broken estimator saturates to)")
    fault_at_s: float | None = option(None, unit="s", ge=0.0,
                                      doc="raise a drive fault at this time; null = never")
    fault_kind: str = option("EncoderError", choices=FAULT_KINDS,
                             doc="the drive fault raised at fault_at_s")


@dataclass
class Plan:
    """What to do with one cycle's feedback."""

    send: bool = True
    delay_s: float = 0.0
    duplicate: bool = False
    hold: bool = False  # reorder: send after the next one
    wrong_length_first: bool = False
    stale_first: bool = False
    spike: int = 0
    velocity_extreme: bool = False


class Injector:
    def __init__(self, cfg: FaultConfig) -> None:
        self.cfg = cfg
        self.rng = random.Random(cfg.seed)
        self.injected: Counter[str] = Counter()
        self.fault_raised = False
        # Read on every Sync: decided once, the configuration is frozen.
        self.active = any((cfg.drop_fraction, cfg.delay_ms, cfg.duplicate_fraction,
                           cfg.reorder_fraction, cfg.silent_at_s is not None,
                           cfg.wrong_length_fraction, cfg.stale_fraction, cfg.spike_fraction,
                           cfg.velocity_extreme_fraction, cfg.fault_at_s is not None))

    def _hit(self, fraction: float) -> bool:
        return fraction > 0.0 and self.rng.random() < fraction

    def due_fault(self, t_enabled: float) -> str | None:
        """The drive fault to raise now, once."""
        if self.cfg.fault_at_s is not None and not self.fault_raised and \
                t_enabled >= self.cfg.fault_at_s:
            self.fault_raised = True
            self.injected[f"fault_{self.cfg.fault_kind}"] += 1
            return self.cfg.fault_kind
        return None

    def plan(self, t_enabled: float) -> Plan:
        c = self.cfg
        p = Plan()
        if c.silent_at_s is not None and c.silent_at_s <= t_enabled < c.silent_at_s + \
                c.silent_for_s:
            self.injected["silent"] += 1
            p.send = False
            return p
        if self._hit(c.drop_fraction):
            self.injected["dropped"] += 1
            p.send = False
            return p
        if c.delay_ms:
            self.injected["delayed"] += 1
            p.delay_s = c.delay_ms * 1e-3
        if self._hit(c.wrong_length_fraction):
            self.injected["wrong_length"] += 1
            p.wrong_length_first = True
        if self._hit(c.stale_fraction):
            p.stale_first = True
        if self._hit(c.spike_fraction):
            self.injected["spike"] += 1
            p.spike = c.spike_counts
        if self._hit(c.velocity_extreme_fraction):
            self.injected["velocity_extreme"] += 1
            p.velocity_extreme = True
        if self._hit(c.duplicate_fraction):
            self.injected["duplicated"] += 1
            p.duplicate = True
        elif self._hit(c.reorder_fraction):
            self.injected["reordered"] += 1
            p.hold = True
        return p
