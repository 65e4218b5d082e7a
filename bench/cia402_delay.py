"""What the CiA 402 one-cycle command delay costs the loop, offline (no bus, no wall clock).

    python bench/cia402_delay.py [--rates 1000,500] [--delays 0,1,2] [--json FILE]

The `cia402` profile's synchronous RPDO is applied at the SYNC after the one it answers, so the
current computed from sample k acts from sample k+1 (plus the drive's own cycle): `sarc-sim
--mode sampled` applies it at once. This runs the paper's scenario sampled, with the command
held back by 0, 1, ... samples, and with the link's quantisation (torque in thousandths of the
0.2 Nm rated torque at 0.1 Nm/A = 0.002 A; velocity in encoder increments per second). It prints
RMS and max e over [T/2, T] and writes JSON (default bench/results/cia402_delay.json).
"""

from __future__ import annotations

import argparse
import json
import math
from collections import deque
from dataclasses import replace
from pathlib import Path

from sarcd import config
from sarcd.control import trajectory
from sarcd.plant.encoder import position_from_counts
from sarcd.plant.plant import Plant
from sarcd.rehearsal import sim

CURRENT_STEP = 0.002  # A: 1/1000 of 0.2 Nm at 0.1 Nm/A (the emulated drive's defaults)


def run(scn: sim.Scenario, delay: int, quantise: bool) -> dict:
    plant = Plant(scn.plant)
    ctrl = config.make_controller(scn)
    ref_of = trajectory.make(scn.trajectory)
    cpr = scn.plant.encoder.counts_per_rev
    rad_per_count = scn.plant.encoder.rad_per_count
    period = 1.0 / scn.control_rate_hz
    n = round(scn.duration / period)
    held: deque[float] = deque([0.0] * delay)
    state = ctrl.initial()
    errors = []
    for k in range(n + 1):
        t = k * period
        fb = plant.feedback()
        q = position_from_counts(fb.counts, cpr)
        qdot = round(fb.velocity / rad_per_count) * rad_per_count if quantise else fb.velocity
        out = ctrl.step(state, t, q, qdot, ref_of(t))
        state = out.state
        if t >= scn.duration / 2:
            errors.append(out.e)
        current = round(out.current / CURRENT_STEP) * CURRENT_STEP if quantise else out.current
        held.append(current)
        if k < n:
            plant.advance(period, held.popleft())
    return {"rms_error_half": math.sqrt(sum(e * e for e in errors) / len(errors)),
            "max_error_half": max(abs(e) for e in errors)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", default="1000,500")
    ap.add_argument("--delays", default="0,1,2")
    ap.add_argument("--json", default=str(Path(__file__).parent / "results" /
                                          "cia402_delay.json"))
    args = ap.parse_args()
    paper = sim.load_scenario("paper")
    out: dict = {"scenario": "paper", "runs": []}
    for rate in (float(r) for r in args.rates.split(",")):
        scn = replace(paper, control_rate_hz=rate)
        base = None
        for delay in (int(d) for d in args.delays.split(",")):
            for quantise in (False, True):
                r = run(scn, delay, quantise)
                base = base or r["rms_error_half"]
                row = {"rate_hz": rate, "delay_samples": delay, "quantised": quantise, **r,
                       "rms_vs_no_delay": r["rms_error_half"] / base}
                out["runs"].append(row)
                print(f"{rate:6.0f} Hz delay {delay} {'quantised' if quantise else 'exact    '}"
                      f"  RMS e [T/2,T] {r['rms_error_half']:.3e} rad"
                      f" (x{row['rms_vs_no_delay']:.2f})  max {r['max_error_half']:.3e}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
