"""How late a bare Python 1 kHz sleep loop wakes on this machine: the floor under sarcd's jitter.

    python bench/sleep_baseline.py [--seconds 10] [--fifo PRIO] [--json FILE]

A wake-up later than one period (1000 us) is a cycle sarcd would count as an overrun even with
no work in it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.progress import Progress


def measure(seconds: float, period: float = 0.001) -> dict:
    n = int(seconds / period)
    late = np.zeros(n)
    progress = Progress(f"bare loop at {1 / period:g} Hz")
    t0 = time.monotonic()
    for k in range(n):
        if progress.enabled and k % 1000 == 999:  # never in a pipe: the loop stays bare
            progress.update(k / n, f"{int((late[:k] > period * 1e6).sum())} wake-ups late")
        due = t0 + k * period
        now = time.monotonic()
        if now < due:
            time.sleep(due - now)
        late[k] = (time.monotonic() - due) * 1e6
    progress.close()
    over_1ms = int((late > 1000).sum())
    over_period = int((late > period * 1e6).sum())  # what sarcd at this period calls overruns
    return {"cycles": n, "period_us": period * 1e6, "p50_us": float(np.percentile(late, 50)),
            "p99_us": float(np.percentile(late, 99)), "p999_us": float(np.percentile(late, 99.9)),
            "max_us": float(late.max()), "over_700us": int((late > 700).sum()),
            "over_1000us": over_1ms, "over_1000us_pct": 100.0 * over_1ms / n,
            "over_period": over_period, "over_period_pct": 100.0 * over_period / n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fifo", type=int, metavar="PRIO")
    ap.add_argument("--json", metavar="FILE", help="also write the figures to FILE")
    args = ap.parse_args()
    if args.fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
    out = json.dumps({"sched": f"FIFO {args.fifo}" if args.fifo else "normal",
                      "seconds": args.seconds, **measure(args.seconds)})
    print(out)
    if args.json:
        Path(args.json).write_text(out + "\n")


if __name__ == "__main__":
    main()
