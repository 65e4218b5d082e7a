"""Offline closed loop: plant + sampler + law, no bus, as fast as the CPU allows.

The plant comes from ``sarcd.plant`` and the law from ``sarcd.control``: the same code the
emulator node and the daemon run, so any difference between them is the bus's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sarcd import config
from sarcd.config import CONFIG_DIR, LawConfig
from sarcd.control import trajectory
from sarcd.plant.encoder import position_from_counts
from sarcd.plant.friction import residual
from sarcd.plant.plant import Plant, PlantParams
from sarcd.results.record import Recorder, row
from sarcd.schema import option

NAMED_SCENARIOS = {"paper": CONFIG_DIR / "paper.yaml"}


@dataclass(frozen=True)
class Scenario(LawConfig):
    duration: float = option(10.0, unit="s", gt=0.0, doc="simulated time")
    mode: str = option("sampled", choices=("sampled", "continuous"),
                       doc="sampled: control at control_rate_hz on encoder counts and the "
                           "drive's velocity; continuous: control at every plant step on the "
                           "true state")
    control_rate_hz: float = option(1000.0, unit="Hz", ge=10.0, le=20000.0,
                                    doc="controller rate in sampled mode")
    plant: PlantParams = option(PlantParams(), doc="the simulated drive")


def load_scenario(name_or_path: str) -> Scenario:
    return config.load(Scenario, NAMED_SCENARIOS.get(name_or_path, Path(name_or_path)))


def run(scn: Scenario, progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """Run the scenario; returns the record's columns and the run's wall time."""
    plant = Plant(scn.plant)
    ctrl = config.make_controller(scn)
    ref_of = trajectory.make(scn.trajectory)
    motor = plant.motor
    friction = scn.plant.motor.friction
    tau_e_hat, t0_hat = scn.sarc.tau_e_hat, scn.sarc.T0_hat
    cpr = scn.plant.encoder.counts_per_rev
    continuous = scn.mode == "continuous"
    period = plant.h if continuous else 1.0 / scn.control_rate_hz
    n = round(scn.duration / period)
    rec = Recorder()
    add = rec.add
    state = ctrl.initial()
    step = ctrl.step
    estimates = ctrl.estimates
    stuck_samples = 0
    report_every = max(1, n // 20)
    wall0 = time.perf_counter()
    for k in range(n + 1):
        t = k * period
        if continuous:
            q, qdot = motor.q, motor.v
        else:
            fb = plant.feedback()
            q, qdot = position_from_counts(fb.counts, cpr), fb.velocity
        ref = ref_of(t)
        out = step(state, t, q, qdot, ref)
        state = out.state
        est = estimates(state)
        omega = residual(friction, tau_e_hat, t0_hat, motor.q, motor.v)
        add(row(t, ref, q, qdot, out, est,
                (motor.q, motor.v, motor.friction if k else 0.0, abs(omega))))
        stuck_samples += motor.stuck
        if k < n:
            plant.advance(period, out.current)
        if progress is not None and k % report_every == 0:
            progress(t)
    wall = time.perf_counter() - wall0
    # The plant's own stuck test: LuGre's motor creeps while it sticks, so q' = 0 would miss it.
    return {"columns": rec.columns(), "wall_time_s": wall, "final_state": state,
            "controller": ctrl, "period": period, "stuck_time_s": stuck_samples * period}
