"""Wall time of the offline paper scenario (issue 2 target: sampled 10 s in <= 2 s).

    python bench/sim_speed.py [--repeat N] [--json FILE]

Prints the figures and writes JSON (default bench/results/sim_speed.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
from dataclasses import replace
from pathlib import Path

from sarcd.rehearsal import sim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=str(Path(__file__).parent / "results" / "sim_speed.json"))
    args = ap.parse_args()
    paper = sim.load_scenario("paper")
    out: dict = {"python": platform.python_version(), "cpus": os.cpu_count(), "runs": {}}
    for name, scn in (("sarc_sampled_1khz", paper),
                      ("pd_sampled_1khz", replace(paper, controller="pd")),
                      ("sarc_continuous", replace(paper, mode="continuous"))):
        walls = [sim.run(scn)["wall_time_s"] for _ in range(args.repeat)]
        out["runs"][name] = {"simulated_s": scn.duration, "wall_s_median": statistics.median(walls),
                             "wall_s_max": max(walls), "repeat": args.repeat}
        print(f"{name:20s} {scn.duration:.0f} s simulated: median {statistics.median(walls):.3f} s"
              f" wall, max {max(walls):.3f} s ({args.repeat} runs)")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
