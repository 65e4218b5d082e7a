"""The two processes over the bus at several loop rates: overruns, latency, jitter, CPU.

    python bench/link.py [--rates 500 1000 2000] [--duration 10] [--rt-priority 50]
                         [--json bench/results/link.json]

Each rate runs `sarc-rig` (vcan0 where it exists, else udp_multicast in a private network
namespace) on the paper's scenario and collects sarcd's summary. A bare 1 kHz sleep loop is
measured first with the same scheduling, as the machine's own floor.
Targets (issue 3): 1 kHz with latency p99 <= 300 us; overruns <= 0.1 %; <= 1 missed feedback in
10,000 cycles; the highest rate held with <= 0.1 % overruns is reported.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
from bench.progress import Progress  # noqa: E402
from sarcd.cli.common import write_json  # noqa: E402
from sarcd.rehearsal import rig  # noqa: E402


def run(cmd: list[str], timeout: float) -> str:
    # sarc-rig exits 1 when sarcd faulted; its JSON still says why, and that is a result.
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if not proc.stdout.strip():
        raise RuntimeError(f"{cmd[2:4]} printed nothing: {proc.stderr[-2000:]}")
    return proc.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0, 2000.0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--rt-priority", type=int, default=None)
    ap.add_argument("--json", default=str(HERE / "results" / "link.json"))
    args = ap.parse_args()
    rt = ["--rt-priority", str(args.rt_priority)] if args.rt_priority else []
    out: dict = {"duration_s": args.duration, "rt_priority": args.rt_priority, "rates": {}}
    base = [sys.executable, str(HERE / "sleep_baseline.py"), "--seconds", "5"]
    if args.rt_priority:
        base += ["--fifo", str(args.rt_priority)]
    out["sleep_baseline"] = json.loads(run(base, 60))
    b = out["sleep_baseline"]
    print(f"bare 1 kHz sleep loop ({b['sched']}): lateness p50 {b['p50_us']:.0f} p99 "
          f"{b['p99_us']:.0f} max {b['max_us']:.0f} us, {b['over_1000us']} wake-ups > 1 ms "
          f"in {b['cycles']}")
    progress = Progress("bench/link.py")
    for n, rate in enumerate(args.rates):
        progress.update(n / len(args.rates), f"{rate:g} Hz next")
        res = json.loads(run([sys.executable, "-m", "sarcd.cli.rig", "--json", "--no-plot",
                              "--rate", str(rate), "--duration", str(args.duration),
                              "--out", str(HERE / "results" / f"link-{rate:g}"), *rt],
                             args.duration + 120))
        s = res["summary"]
        slots = s["cycles"] + s["skipped_slots"]
        row = {
            "bus": res["bus"], "cycles": s["cycles"], "overruns": s["overruns"],
            "overrun_pct": 100.0 * s["overruns"] / max(slots, 1),
            "missed_feedback": s["missed_feedback"],
            "missed_per_10k": 1e4 * s["missed_feedback"] / max(s["cycles"], 1),
            "latency_us": s["latency_us"], "period_jitter_us": s["period_jitter_us"],
            "cpu_pct_sarcd": 100.0 * s["cpu_s"] / args.duration,
            "cpu_pct_emulator": 100.0 * res["emulator"].get("cpu_s", float("nan")) /
            max(res["emulator"].get("wall_s", args.duration), 1e-9),
            "rms_error_half": s.get("rms_error_half"),
            "rms_error_half_ratio_to_sim": res["rms_error_half_ratio_to_sim"],
            "faults": s["faults"],
        }
        out["rates"][f"{rate:g}"] = row
        # A figure with no samples is null in sarcd's JSON: printed as nan.
        lat, jit = rig.figures(row["latency_us"]), rig.figures(row["period_jitter_us"])
        print(f"{rate:6g} Hz over {row['bus']}: overruns {row['overruns']} "
              f"({row['overrun_pct']:.2f} %), missed {row['missed_feedback']} "
              f"({row['missed_per_10k']:.1f}/10k), latency p50/p99/max {lat['p50']:.0f}/"
              f"{lat['p99']:.0f}/{lat['max']:.0f} us, jitter p50/p99/max {jit['p50']:.0f}/"
              f"{jit['p99']:.0f}/{jit['max']:.0f} us, CPU sarcd {row['cpu_pct_sarcd']:.0f} % "
              f"emulator {row['cpu_pct_emulator']:.0f} %, rms [T/2,T] "
              f"{rig.num(row['rms_error_half']):.3g} "
              f"(x{rig.num(row['rms_error_half_ratio_to_sim']):.2f} sim)")
    progress.close()
    held = [float(r) for r, v in out["rates"].items() if v["overrun_pct"] <= 0.1]
    out["highest_rate_within_0.1pct_overruns"] = max(held) if held else None
    print(f"highest rate with <= 0.1 % overruns: {out['highest_rate_within_0.1pct_overruns']}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, out)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
