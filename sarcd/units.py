"""Encoder counts to radians, the one conversion the daemon and the simulator share."""

from __future__ import annotations

import math


def position_from_counts(count: int, counts_per_rev: int) -> float:
    """Centre of the count's interval: the unbiased position for a floor quantiser."""
    return (count + 0.5) * (2.0 * math.pi / counts_per_rev)
