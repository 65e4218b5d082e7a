"""What one operation of sarcd's cycle costs right after the CPU has idled, against back to back.

    python bench/cold_ops.py [--period 0.001] [--samples 3000] [--cpu 1] [--json FILE]

sarcd sleeps most of every period, so each operation of its cycle runs on caches its idle time
has cooled (on this VM an idle CPU halts and its host runs other work there). Each sample
sleeps one period, then times one operation (round robin) in thread CPU time; the same
operation is also timed back to back. An empty timing, measured the same way, is subtracted.
The median of each is reported, in microseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.cpus import on_cpu
from sarcd.daemon.loop import Histogram
from sarcd.results.record import COLUMNS, Recorder

WARM_REPEAT = 200


def operations() -> dict[str, Callable[[], None]]:
    bins_np = np.zeros(50_001, dtype=np.int64)
    bins_list = [0] * 50_001
    hist = Histogram()
    rec = Recorder(maxlen=60_000)
    row = tuple(float(i) for i in range(len(COLUMNS)))

    def numpy_bin() -> None:
        bins_np[min(int(123.4), 50_000)] += 1

    def list_bin() -> None:
        bins_list[min(int(123.4), 50_000)] += 1

    # A histogram bin in numpy and in a list, sarcd's Histogram.add (a list's), and the
    # record's ring row (numpy's row assignment: a struct packed through a memoryview cost
    # less back to back and more cold, 21 against 14-16 us, so the ring kept numpy's).
    return {"empty": lambda: None, "numpy_bin_increment": numpy_bin,
            "list_bin_increment": list_bin, "Histogram.add": lambda: hist.add(123.4),
            "Recorder.add": lambda: rec.add(row)}


def measure(period: float, samples: int) -> dict[str, dict[str, float]]:
    ops = operations()
    names = list(ops)
    clock = time.thread_time_ns
    cold: dict[str, list[int]] = {n: [] for n in names}
    for k in range(samples):
        time.sleep(period)
        name = names[k % len(names)]
        op = ops[name]
        t0 = clock()
        op()
        cold[name].append(clock() - t0)
    warm: dict[str, list[int]] = {n: [] for n in names}
    for name in names:
        op = ops[name]
        for _ in range(WARM_REPEAT):
            t0 = clock()
            op()
            warm[name].append(clock() - t0)
    base_cold = float(np.median(cold["empty"]))
    base_warm = float(np.median(warm["empty"]))
    out = {}
    for name in names[1:]:
        c = float(np.median(cold[name])) - base_cold
        w = float(np.median(warm[name])) - base_warm
        out[name] = {"cold_us": c / 1e3, "warm_us": w / 1e3, "samples": len(cold[name])}
    out["empty"] = {"cold_us": base_cold / 1e3, "warm_us": base_warm / 1e3,
                    "samples": len(cold["empty"])}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--period", type=float, default=0.001, help="idle before each sample, s")
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--cpu", type=int, default=None, help="run on this CPU (default: any)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures to FILE")
    args = ap.parse_args()
    if args.period <= 0 or args.samples < 10:
        ap.error("--period must be > 0 and --samples at least 10")
    if args.cpu is not None and args.cpu not in os.sched_getaffinity(0):
        ap.error(f"--cpu {args.cpu}: this process may run on CPUs "
                 f"{sorted(os.sched_getaffinity(0))} only")
    with on_cpu(args.cpu):
        figures = measure(args.period, args.samples)
    for name, f in figures.items():
        label = "timer pair itself" if name == "empty" else "net of the timer pair"
        print(f"{name:22s} cold {f['cold_us']:6.2f} us  warm {f['warm_us']:6.2f} us  ({label})")
    out = {"period_s": args.period, "samples": args.samples, "cpu": args.cpu, "ops": figures}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
