"""Several axes on one bus, two processes: sarcd's CPU per axis per cycle, latency, overruns,
each against the machine's floor measured right before it.

    python bench/axes.py [--cases 1x500 2x500 4x500 1x1000 2x1000 1x2000] [--duration 10]
                         [--rt-priority 50] [--placement none,split,shared]
                         [--cycle same-cycle,pipelined] [--json bench/results/axes.json]

A case NxR is N axes at R Hz: one sarcd (``axes:``, node 1 the paper's reference, the others
sines of their own) and one ``drive-emulator --nodes 1..N`` (node n's motor J = 2/n^0.5), over
vcan0 where it exists, else udp_multicast in a private network namespace (root). Before each
run, the bare sleep loop of bench/sleep_baseline.py at that period gives the floor: the share
of wake-ups later than one period, which sarcd would count as overruns with no work at all.
Each axis's RMS error over [T/2, T] is compared with its own sarc-sim sampled run.

``--placement``: ``none`` leaves both processes to the scheduler; ``split`` puts sarcd (and
the floor's loop) on CPU 1 and the emulator on CPU 0, as a deployment isolates the controller
from other work; ``shared`` puts both on CPU 1, so that the emulator's answer (and sarcd's
wake-up on it) needs no other CPU woken. Several placements run each case once per
placement, one after the other; before its floor, every run records bench/wakeup.py's
process round trip on one CPU and across two. The floor runs on sarcd's CPU (unpinned for
``none``) with the emulator not running. Where none of the floor's wake-ups was late, the
ratio to it is given as a lower bound (to 3/n, the rule of three). At the end, per rate
with several axis counts, sarcd's CPU per cycle is split into a fixed part and a part per
added axis.

``--cycle``: ``same-cycle`` (sarcd's default: Sync, wait for the answers, commands) or
``pipelined`` (``loop.pipelined``: commands from the answers to the last cycle's Sync, then
the next Sync); several run each case once per cycle, one after the other, each with the
bare transport loop of its own kind.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from bench import buses, wakeup  # noqa: E402
from bench.cpus import on_cpu  # noqa: E402
from bench.progress import Progress  # noqa: E402
from bench.sleep_baseline import measure  # noqa: E402
from bench.transport import bare_cycle  # noqa: E402
from sarcd.cli.common import write_json  # noqa: E402
from sarcd.control import trajectory  # noqa: E402
from sarcd.daemon import DaemonConfig, bus_load_pct  # noqa: E402
from sarcd.daemon.settings import AxisConfig  # noqa: E402
from sarcd.host import rt  # noqa: E402
from sarcd.rehearsal import rig, sim  # noqa: E402
from sarcd.results.metrics import summary as record_summary  # noqa: E402
from sarcd.schema import build  # noqa: E402


def axis_setup(n: int) -> tuple[dict, dict]:
    """Node n's reference and motor."""
    traj = {"kind": "cosine", "amplitude": 0.2, "omega": 5.0, "offset": -0.2} if n == 1 else \
        {"kind": "sine", "amplitude": 0.3, "omega": 1.0 + n}
    return traj, {"J": round(2.0 / n ** 0.5, 3)}


def sim_rms_half(n: int, rate: float, duration: float) -> float:
    traj, motor = axis_setup(n)
    scn = sim.load_scenario("paper")
    plant = replace(scn.plant, motor=build(type(scn.plant.motor), {"J": motor["J"],
                                                                   "B": scn.plant.motor.B}))
    res = sim.run(replace(scn, trajectory=trajectory.parse(traj), plant=plant,
                          control_rate_hz=rate, duration=duration))
    return record_summary(res["columns"], res["period"])["rms_error_half"]


def bus_load(n_axes: int, rate: float) -> tuple[float, str | None]:
    """sarcd's bus-load figure for the case, and why its check would refuse it (or None)."""
    cfg = DaemonConfig()
    load = bus_load_pct(replace(cfg, loop=replace(cfg.loop, rate_hz=rate),
                                axes=tuple(AxisConfig(node_id=n) for n in range(1, n_axes + 1))))
    if load > cfg.bus.max_load_pct:
        return load, f"bus load {load:.0f}% > {cfg.bus.max_load_pct:g}%"
    return load, None


def run_case(bus: rig.Bus, n_axes: int, rate: float, duration: float, sarcd_args: list[str],
             emu_args: list[str], out: Path, timer_slack_ns: int | None = None,
             pipelined: bool = False) -> dict:
    nodes = list(range(1, n_axes + 1))
    sarcd: dict = {"loop": {"max_missed_feedback": 100,  # as config/sarcd-vm.yaml: the run lasts
                            "pipelined": pipelined},
                   "axes": [{"node_id": n, "trajectory": axis_setup(n)[0]} for n in nodes]}
    if timer_slack_ns is not None:
        sarcd["realtime"] = {"timer_slack_ns": timer_slack_ns}
    emu = {"axes": [{"node_id": n, "plant": {"motor": axis_setup(n)[1]}} for n in nodes]}
    out.mkdir(parents=True, exist_ok=True)
    (out / "sarcd.yaml").write_text(yaml.safe_dump(sarcd))
    (out / "emulator.yaml").write_text(yaml.safe_dump(emu))
    res = rig.run_pair(bus, out, duration,
                       ["--rate", str(rate), "--config", str(out / "sarcd.yaml"), *sarcd_args],
                       ["--config", str(out / "emulator.yaml"), "--nodes",
                        ",".join(map(str, nodes)), *emu_args], record=True)
    s = res["summary"]
    slots = s["cycles"] + s["skipped_slots"]
    emu_out = res["emulator"]
    row = {"cycles": s["cycles"], "overruns": s["overruns"],
           "overrun_pct": 100.0 * s["overruns"] / max(slots, 1),
           "missed_feedback": s["missed_feedback"], "latency_us": s["latency_us"],
           "sample_age_us": s["sample_age_us"],
           "cpu_us_per_cycle": 1e6 * s["cpu_loop_s"] / max(s["cycles"], 1),
           "cpu_pct_emulator": 100.0 * emu_out.get("cpu_s", float("nan")) /
           max(emu_out.get("wall_s", duration), 1e-9),
           "faults": s["faults"], "rms_ratio_to_sim": {},
           # what each process's settings did take (a refused affinity only warns)
           "realtime": {"sarcd": s.get("realtime"), "emulator": emu_out.get("realtime")}}
    row["cpu_us_per_axis_per_cycle"] = row["cpu_us_per_cycle"] / n_axes
    for n in nodes:
        got = rig.num(s["axes"][str(n)].get("rms_error_half"))
        row["rms_ratio_to_sim"][str(n)] = got / sim_rms_half(n, rate, duration)
    return row


def floor_bound_pct(floor: dict) -> float:
    """The floor's late-wake-up rate, or when none of its n wake-ups was late, the 95 % upper
    bound of that rate (3/n, the rule of three: a rate of 3/n shows no late wake-up in n only
    5 % of the time). A ratio to it is a lower bound of the ratio to the floor, where the floor
    itself gives none; with late wake-ups it is the ratio itself."""
    return floor["late_pct"] if floor["over_period"] else 300.0 / floor["cycles"]


def cpu_split(cases: dict[str, dict]) -> dict[str, dict[str, float]]:
    """Per rate and placement run with two or more axis counts, sarcd's CPU per cycle as a
    fixed part and a part per added axis (least squares over those cases), keyed "R Hz P"."""
    groups: dict[tuple[float, str, str], list[tuple[int, float]]] = {}
    for row in cases.values():
        if "refused" not in row:
            groups.setdefault((row["rate_hz"], row["placement"],
                               row.get("cycle", SAME_CYCLE)), []).append(
                (row["axes"], row["cpu_us_per_cycle"]))
    out = {}
    for (rate, place, cycle), points in sorted(groups.items()):
        if len({n for n, _ in points}) < 2:
            continue
        per_axis, fixed = np.polyfit([n for n, _ in points], [c for _, c in points], 1)
        key = f"{rate:g} Hz {place}" + ("" if cycle == SAME_CYCLE else f" {cycle}")
        out[key] = {"cpu_us_per_added_axis": float(per_axis),
                    "cpu_us_per_cycle_fixed": float(fixed), "cases": len(points)}
    return out


# sarcd's CPU and the emulator's; "none" leaves both to the scheduler.
PLACEMENTS: dict[str, tuple[int, int] | None] = {"none": None, "split": (1, 0), "shared": (1, 1)}


SAME_CYCLE, PIPELINED = "same-cycle", "pipelined"
CYCLES = (SAME_CYCLE, PIPELINED)


def _names(text: str, known: Iterable[str], what: str) -> list[str]:
    names, known = text.split(","), list(known)
    for name in names:
        if name not in known:
            raise argparse.ArgumentTypeError(
                f"unknown {what} {name!r} (choose from {', '.join(known)})")
    if len(set(names)) != len(names):  # a second run of one would overwrite the first's
        raise argparse.ArgumentTypeError(f"a {what} named twice in {text!r}")
    return names


def cycles(text: str) -> list[str]:
    return _names(text, CYCLES, "cycle")


def placements(text: str) -> list[str]:
    names = _names(text, PLACEMENTS, "placement")
    if any(PLACEMENTS[n] for n in names) and not {0, 1} <= os.sched_getaffinity(0):
        raise argparse.ArgumentTypeError("placing sarcd and the emulator needs CPUs 0 and 1")
    return names


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+",
                    default=["1x500", "2x500", "4x500", "1x1000", "2x1000", "4x1000", "1x2000"])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--rt-priority", type=int, default=None)
    ap.add_argument("--timer-slack-ns", type=int, default=None,
                    help="sarcd's realtime.timer_slack_ns, and the floor's (Linux default 50 us)")
    ap.add_argument("--placement", type=placements, default=["none"],
                    help="comma-separated, each case once per placement: none (the "
                         "scheduler's choice, the default), split (sarcd and the floor's loop "
                         "on CPU 1, the emulator on CPU 0), shared (both on CPU 1)")
    ap.add_argument("--cycle", type=cycles, default=[SAME_CYCLE],
                    help="comma-separated, each case once per cycle: same-cycle (the "
                         "default) or pipelined (loop.pipelined)")
    ap.add_argument("--json", default=str(HERE / "results" / "axes.json"))
    args = ap.parse_args()
    bus = buses.pick("bench/axes.py")
    rt_args = ["--rt-priority", str(args.rt_priority)] if args.rt_priority else []
    # The floor under the same scheduling and timer slack as sarcd (and on its CPU, below).
    rt.apply(rt.RealtimeConfig(sched_fifo_priority=args.rt_priority,
                               timer_slack_ns=args.timer_slack_ns))
    result: dict = {"bus": bus.interface, "duration_s": args.duration,
                    "rt_priority": args.rt_priority, "timer_slack_ns": args.timer_slack_ns,
                    "placements": args.placement, "cycles": args.cycle, "cases": {}}
    progress = Progress("bench/axes.py")
    runs = [(case, place, cycle) for case in args.cases for place in args.placement
            for cycle in args.cycle]
    for done, (case, place, cycle) in enumerate(runs):
        progress.update(done / len(runs), f"{case} next")
        n_axes, rate = int(case.split("x")[0]), float(case.split("x")[1])
        cpus = PLACEMENTS[place]
        name = case + ("" if args.placement == ["none"] else f"-{place}") \
            + ("" if args.cycle == [SAME_CYCLE] else f"-{cycle}")
        load, why = bus_load(n_axes, rate)
        if why is not None:
            print(f"{n_axes} axes at {rate:g} Hz: refused ({why})")
            result["cases"][name] = {"refused": why, "placement": place, "cycle": cycle}
            continue
        w = wakeup.measure(int(2.0 * rate), 1.0 / rate)
        # The floor right before each run, not once per rate: this machine's stalls come in
        # bursts of seconds to minutes, and a floor from minutes earlier says nothing of them.
        with on_cpu(None if cpus is None else cpus[0]):  # sarcd's, only while measuring
            f = measure(5.0, 1.0 / rate)
        f["late_pct"] = f["over_period_pct"]
        print(f"floor at {rate:g} Hz: {f['late_pct']:.2f} % wake-ups later than a period, "
              f"p99 {f['p99_us']:.0f} us; a process round trip p50/p99 "
              + ", ".join(f"{k} {v['p50_us']:.0f}/{v['p99_us']:.0f} us" for k, v in w.items()))
        sarcd_args, emu_args = list(rt_args), list(rt_args)
        if cpus:
            sarcd_args += ["--cpus", str(cpus[0])]
            emu_args += ["--cpus", str(cpus[1])]
        row = run_case(bus, n_axes, rate, args.duration, sarcd_args, emu_args,
                       HERE / "results" / f"axes-{name}", args.timer_slack_ns,
                       pipelined=cycle == PIPELINED)
        floor = f["late_pct"]
        row.update(axes=n_axes, rate_hz=rate, placement=place, cycle=cycle,
                   bus_load_pct=load, floor=f,
                   wakeup=w,
                   overrun_ratio_to_floor=row["overrun_pct"] / floor if floor else None,
                   overrun_ratio_to_floor_bound=row["overrun_pct"] / floor_bound_pct(f))
        # The same frames with no sarcd and no drive code: the transport's share.
        bare = row["bare_cycle"] = bare_cycle(bus, n_axes, rate, min(5.0, args.duration), cpus,
                                              pipelined=cycle == PIPELINED)
        row["cpu_us_per_axis_per_cycle_net"] = \
            (row["cpu_us_per_cycle"] - bare["cpu_us_per_cycle"]) / n_axes
        print(f"{n_axes} axes at {rate:g} Hz ({place}, {cycle}): overruns "
              f"{row['overrun_pct']:.2f} % "
              f"(floor {floor:.2f} %, " + (f"x{row['overrun_ratio_to_floor']:.1f}" if floor
                                            else f"x>={row['overrun_ratio_to_floor_bound']:.1f}")
              + "),"
              f" latency p99 {rig.figures(row['latency_us'])['p99']:.0f} us, sarcd CPU "
              f"{row['cpu_us_per_axis_per_cycle']:.0f} us/axis/cycle "
              f"({row['cpu_us_per_axis_per_cycle_net']:.0f} net of the bare loop's "
              f"{bare['cpu_us_per_cycle']:.0f} us/cycle, which overran "
              f"{bare['overrun_pct']:.2f} %), emulator "
              f"{row['cpu_pct_emulator']:.0f} %, missed {row['missed_feedback']}, sample age "
              f"p50 {rig.figures(row['sample_age_us'])['p50']:.0f} us, RMS x sim "
              + " ".join(f"{v:.2f}" for v in row["rms_ratio_to_sim"].values())
              + f", faults {row['faults'] or 'none'}")
        result["cases"][name] = row
    progress.close()
    result["cpu_split"] = cpu_split(result["cases"])
    write_json(args.json, result)
    for rate, split in result["cpu_split"].items():
        print(f"sarcd CPU at {rate}: {split['cpu_us_per_cycle_fixed']:.0f} us per cycle "
              f"fixed + {split['cpu_us_per_added_axis']:.0f} us per added axis "
              f"({split['cases']} cases)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
