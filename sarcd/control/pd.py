"""The PD baseline of Fig. 3: i = -Kp e - Kd e'."""

from __future__ import annotations

import math
from dataclasses import dataclass

from sarcd.control.base import Output, Reference
from sarcd.schema import option


@dataclass(frozen=True)
class PDParams:
    kp: float = option(10.0, unit="A/rad", gt=0.0, doc="proportional gain")
    kd: float = option(2.5, unit="A s/rad", ge=0.0, doc="derivative gain")
    current_limit: float = option(40.0, unit="A", gt=0.0, doc="command clamp")


class PDController:
    ESTIMATES: tuple[str, ...] = ()

    def __init__(self, params: PDParams) -> None:
        self.p = params

    def initial(self) -> None:
        return None

    def step(self, state: None, t: float, q: float, qdot: float, ref: Reference) -> Output:
        e = q - ref.q
        ed = qdot - ref.v
        raw = -self.p.kp * e - self.p.kd * ed
        lim = self.p.current_limit
        i = lim if raw > lim else -lim if raw < -lim else raw
        return Output(i, None, e, ed, math.nan, i != raw, False)

    def estimates(self, state: None) -> dict[str, float]:
        return {}
