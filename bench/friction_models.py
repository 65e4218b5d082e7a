"""SARC and PD on the static friction map and on LuGre (issue 16), sampled at 1 kHz.

    python bench/friction_models.py [--slow-duration 60] [--json FILE]

Runs the paper's trajectory (10 s) and the slow one, 0.2 cos(0.5 t) - 0.2 (--slow-duration s),
each with PD and SARC on either friction model. Reported per run: RMS and max |e| over [T/2, T],
stuck time (the plant's own test), final estimates, current roughness (RMS of the
sample-to-sample current change, first and last 10 %), and the share of the squared error over
[T/2, T] that falls within 50 ms of a velocity reversal of the reference. Then the targets
(SARC on LuGre within 3x of SARC on the map, and at least 50x better than PD on LuGre), and the
plant step: the paper's SARC run on LuGre at 20 and 100 kHz, closed loop, with the drive's
velocity tracker kept at 20 kHz, and its current replayed open loop.
Writes JSON (default bench/results/friction-models.json).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from sarcd.control import trajectory  # noqa: E402
from sarcd.plant.encoder import counts  # noqa: E402
from sarcd.plant.friction import FrictionModel  # noqa: E402
from sarcd.plant.lugre import LugreParams  # noqa: E402
from sarcd.plant.plant import Plant, PlantParams  # noqa: E402
from sarcd.rehearsal import sim  # noqa: E402
from sarcd.results.metrics import summary  # noqa: E402
from sarcd.schema import as_dict  # noqa: E402


def with_model(scn: sim.Scenario, kind: str, rate_hz: float = 20000.0) -> sim.Scenario:
    fr = scn.plant.motor.friction
    model = FrictionModel("lugre", LugreParams()) if kind == "lugre" else fr.model
    motor = replace(scn.plant.motor, friction=replace(fr, model=model))
    return replace(scn, plant=replace(scn.plant, rate_hz=rate_hz, motor=motor))


def reversal_share(cols: dict[str, np.ndarray]) -> float:
    t, e, vd = cols["t"], cols["q"] - cols["qd"], cols["qd_dot"]
    half = t >= t[-1] / 2
    flips = t[1:][np.sign(vd[1:]) != np.sign(vd[:-1])]
    near = np.zeros_like(t, dtype=bool)
    for tf in flips:
        near |= np.abs(t - tf) <= 0.05
    return float(np.sum(e[half & near] ** 2) / np.sum(e[half] ** 2))


def figures(res: dict) -> dict:
    cols = res["columns"]
    m = summary(cols, res["period"])
    return {"rms_error_half": m["rms_error_half"], "max_error_half": m["max_error_half"],
            "stuck_time_s": res["stuck_time_s"], "final_estimates": m["final_estimates"],
            "current_rms_diff": m["current_rms_diff"],
            "error_share_near_reversals": reversal_share(cols), "wall_time_s": res["wall_time_s"]}


class TrackerAt20kHz(Plant):
    """The motor at the plant rate, the drive's velocity tracker at 20 kHz (as the 20 kHz run)."""

    def __init__(self, params: PlantParams, q0: float = 0.0) -> None:
        self.sub = round(params.rate_hz / 20000.0)
        super().__init__(replace(params, rate_hz=20000.0), q0)

    def advance(self, duration: float, current: float) -> None:
        i = self.limit(current)
        self.current = i
        total = duration + self._carry
        n = int(total / self.h + 1e-9)
        self._carry = total - n * self.h
        for _ in range(n):
            for _ in range(self.sub):
                self.motor.step(self.h / self.sub, i)
            self.tracker.update(counts(self.p.encoder, self.motor.q), self.h)
        self.time += n * self.h


def replay(scn: sim.Scenario, current: np.ndarray, period: float) -> tuple[np.ndarray, ...]:
    plant = Plant(scn.plant)
    q, f = np.empty(len(current)), np.empty(len(current))
    for k, i in enumerate(current):
        q[k], f[k] = plant.motor.q, plant.motor.friction
        plant.advance(period, i)
    return q, f


def plant_step(paper: sim.Scenario) -> dict:
    lug20, lug100 = with_model(paper, "lugre"), with_model(paper, "lugre", 100000.0)
    r20, r100 = sim.run(lug20), sim.run(lug100)
    # The same closed loop with only the motor at 100 kHz: sim.run builds its plant by name.
    sim.Plant = TrackerAt20kHz
    try:
        r100_t20 = sim.run(lug100)
    finally:
        sim.Plant = Plant
    q20, f20 = replay(lug20, r20["columns"]["i"], r20["period"])
    q100, f100 = replay(lug100, r20["columns"]["i"], r20["period"])
    rms = [summary(r["columns"], r["period"])["rms_error_half"] for r in (r20, r100, r100_t20)]
    return {
        "closed_loop_rms_error_half": {"20kHz": rms[0], "100kHz": rms[1],
                                       "100kHz_tracker_20kHz": rms[2]},
        "closed_loop_ratio_100_over_20": rms[1] / rms[0],
        "closed_loop_ratio_tracker_kept": rms[2] / rms[0],
        "replay_max_abs_dq_rad": float(np.max(np.abs(q20 - q100))),
        "replay_q_range_rad": float(np.ptp(q20)),
        "replay_friction_rms_diff_A": float(np.sqrt(np.mean((f20 - f100) ** 2))),
        "replay_friction_rms_A": float(np.sqrt(np.mean(f20 ** 2))),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--slow-duration", type=float, default=60.0, metavar="S")
    ap.add_argument("--json", default=str(HERE / "results" / "friction-models.json"))
    args = ap.parse_args()
    paper = sim.load_scenario("paper")
    slow = replace(paper, duration=args.slow_duration, trajectory=trajectory.TrajectorySpec(
        "cosine", replace(paper.trajectory.params, omega=0.5)))
    runs: dict = {}
    for traj, base in (("paper", paper), ("slow", slow)):
        for kind in ("static", "lugre"):
            for ctrl in ("pd", "sarc"):
                r = figures(sim.run(with_model(replace(base, controller=ctrl), kind)))
                runs[f"{traj}/{kind}/{ctrl}"] = r
                est = r["final_estimates"]
                print(f"{traj:5s} {kind:6s} {ctrl:4s} rms e {r['rms_error_half']:.3g}  max "
                      f"{r['max_error_half']:.3g} rad  stuck {r['stuck_time_s']:.2f} s  "
                      f"roughness {r['current_rms_diff']['first_10pct']:.3f}/"
                      f"{r['current_rms_diff']['last_10pct']:.3f} A  near reversals "
                      f"{r['error_share_near_reversals']:.0%}"
                      + (f"  J {est['J_hat']:.3f} B+k {est['Bk_hat']:.2f} "
                         f"tau_st {est['tau_st_hat']:.3f}" if est else ""), flush=True)
    targets = {}
    for traj in ("paper", "slow"):
        sarc_l = runs[f"{traj}/lugre/sarc"]["rms_error_half"]
        targets[traj] = {
            "sarc_lugre_over_sarc_static": sarc_l / runs[f"{traj}/static/sarc"]["rms_error_half"],
            "pd_lugre_over_sarc_lugre": runs[f"{traj}/lugre/pd"]["rms_error_half"] / sarc_l}
        print(f"{traj}: SARC LuGre / SARC static "
              f"{targets[traj]['sarc_lugre_over_sarc_static']:.2f}x (target <= 3), PD / SARC on "
              f"LuGre {targets[traj]['pd_lugre_over_sarc_lugre']:.0f}x (target >= 50)")
    step = plant_step(paper)
    print("plant step, paper SARC on LuGre: closed-loop RMS e 100/20 kHz "
          f"{step['closed_loop_ratio_100_over_20']:.3f}, with the tracker kept at 20 kHz "
          f"{step['closed_loop_ratio_tracker_kept']:.4f}; replayed current: max |dq| "
          f"{step['replay_max_abs_dq_rad']:.2g} rad, friction RMS diff "
          f"{step['replay_friction_rms_diff_A']:.2g} of {step['replay_friction_rms_A']:.2f} A")
    out = {"lugre": as_dict(LugreParams()), "runs": runs,
           "targets": targets, "plant_step": step}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
