"""The paper's scenario through sarcd itself over each drive profile, against the floor.

    python bench/profiles.py [--cases native cia402 odrive-streamed odrive-rtr] [--rate 1000]
                             [--duration 10] [--rt-priority N] [--json bench/results/profiles.json]

Each case is one ``sarc-rig`` pair (sarcd and drive-emulator, two processes) over vcan0 where it
exists, else udp_multicast in a private network namespace (root). sarcd runs the paper's
config with ``link: {kind: K}`` (odrive: ``sampling: streamed|rtr``), the emulator the same
profile (cia402: a 100 ms SYNC timeout; odrive streamed: estimates every 1 ms, rtr: none
streamed). Before the first case, the bare deadline loop of bench/sleep_baseline.py at the same
period gives the machine's floor: the share of wake-ups later than one period. Printed and
written per case: RMS e over [T/2, T] and its ratio to ``sarc-sim`` sampled (cia402 also to the
sim with its one-cycle command delay and the link's quantisation, bench/cia402_delay.py), the
overrun rate and its ratio to the floor, misses, and the latency from feedback received to
command sent.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from bench import buses  # noqa: E402
from bench.cia402_delay import run as delayed_sim  # noqa: E402
from bench.progress import Progress  # noqa: E402
from bench.sleep_baseline import measure  # noqa: E402
from sarcd.cli.common import write_json  # noqa: E402
from sarcd.host import rt  # noqa: E402
from sarcd.rehearsal import rig, sim  # noqa: E402
from sarcd.results.metrics import summary as record_summary  # noqa: E402

CASES = {
    # name: (sarcd link section, emulator profile section)
    "native": (None, None),
    "cia402": ({"kind": "cia402"}, {"kind": "cia402", "sync_timeout_ms": 100}),
    "odrive-streamed": ({"kind": "odrive", "sampling": "streamed", "encoder_ms": 1.0},
                        {"kind": "odrive", "encoder_ms": 1.0}),
    "odrive-rtr": ({"kind": "odrive", "sampling": "rtr"}, {"kind": "odrive", "encoder_ms": 0.0}),
}


def references(rate: float, duration: float) -> dict:
    scn = replace(sim.load_scenario("paper"), control_rate_hz=rate, duration=duration)
    res = sim.run(scn)
    return {"sampled": record_summary(res["columns"], res["period"])["rms_error_half"],
            "delayed_1": delayed_sim(scn, 1, True)["rms_error_half"]}


def run_case(bus: rig.Bus, case: str, rate: float, duration: float, rt_args: list[str],
             out: Path) -> dict:
    link, profile = CASES[case]
    out.mkdir(parents=True, exist_ok=True)
    sarcd_cfg: dict = {"loop": {"max_missed_feedback": 100}}  # as config/sarcd-vm.yaml
    if link:
        sarcd_cfg["link"] = link
    (out / "sarcd.yaml").write_text(yaml.safe_dump(sarcd_cfg))
    emu_args = []
    if profile:
        (out / "emulator.yaml").write_text(yaml.safe_dump({"profile": profile}))
        emu_args = ["--config", str(out / "emulator.yaml")]
    res = rig.run_pair(bus, out, duration,
                       ["--rate", str(rate), "--config", str(out / "sarcd.yaml"), *rt_args],
                       [*emu_args, *rt_args], record=False)
    s = res["summary"]
    axis = next(iter(s["axes"].values()))
    slots = s["cycles"] + s["skipped_slots"]
    return {"sarcd_rc": res["sarcd_rc"], "cycles": s["cycles"], "overruns": s["overruns"],
            "skipped_slots": s["skipped_slots"],
            "overrun_pct": 100.0 * s["overruns"] / max(slots, 1),
            "missed_feedback": s["missed_feedback"], "latency_us": s["latency_us"],
            "rms_error_half": rig.num(axis.get("rms_error_half")),
            "faults": s["faults"], "fault_detail": s.get("fault_detail")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--rt-priority", type=int, default=None)
    ap.add_argument("--json", default=str(HERE / "results" / "profiles.json"))
    args = ap.parse_args()
    bus = buses.pick("bench/profiles.py")
    rt_args = ["--rt-priority", str(args.rt_priority)] if args.rt_priority else []
    if args.rt_priority:  # the floor under the same scheduling as the pair
        rt.apply(rt.RealtimeConfig(sched_fifo_priority=args.rt_priority))
    progress = Progress("bench/profiles.py")
    floor = measure(5.0, 1.0 / args.rate)
    ref = references(args.rate, args.duration)
    print(f"floor at {args.rate:g} Hz: {floor['over_period_pct']:.2f} % wake-ups later than a "
          f"period, p99 {floor['p99_us']:.0f} us; sarc-sim sampled RMS {ref['sampled']:.3e}, "
          f"with the one-cycle delay {ref['delayed_1']:.3e}")
    result: dict = {"bus": bus.interface, "rate_hz": args.rate, "duration_s": args.duration,
                    "rt_priority": args.rt_priority, "load_avg": os.getloadavg(),
                    "floor": floor, "sim": ref, "cases": {}}
    # A quiet machine may wake late not once in the floor's 5 s: then the ratio is taken to one
    # late wake-up in that many, an upper bound on the true ratio, and flagged as such.
    late = floor["over_period_pct"] or 100.0 / floor["cycles"]
    result["floor_bounded"] = not floor["over_period_pct"]
    for done, case in enumerate(args.cases):
        progress.update(done / len(args.cases), f"{case} next")
        row = run_case(bus, case, args.rate, args.duration, rt_args,
                       HERE / "results" / f"profiles-{case}")
        row["rms_ratio_to_sim"] = row["rms_error_half"] / ref["sampled"]
        if case == "cia402":
            row["rms_ratio_to_delayed_sim"] = row["rms_error_half"] / ref["delayed_1"]
        row["overrun_ratio_to_floor"] = row["overrun_pct"] / late
        lat = rig.figures(row["latency_us"])
        extra = (f" (x{row['rms_ratio_to_delayed_sim']:.2f} the delayed sim)"
                 if case == "cia402" else "")
        bound = "<=" if result["floor_bounded"] else ""
        print(f"{case}: RMS {row['rms_error_half']:.3e} x{row['rms_ratio_to_sim']:.2f} sim"
              f"{extra}; overruns {row['overrun_pct']:.2f} % (floor {late:.2f} %, "
              f"{bound}x{row['overrun_ratio_to_floor']:.1f}); missed "
              f"{row['missed_feedback']}; latency p50/p99/max {lat['p50']:.0f}/"
              f"{lat['p99']:.0f}/{lat['max']:.0f} us; faults "
              f"{row['faults'] or 'none'}")
        result["cases"][case] = row
    progress.close()
    write_json(args.json, result)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
