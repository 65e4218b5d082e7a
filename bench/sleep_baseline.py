"""How late a bare Python 1 kHz sleep loop wakes on this machine: the floor under sarcd's jitter.

    python bench/sleep_baseline.py [--seconds 10] [--fifo PRIO]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def measure(seconds: float, period: float = 0.001) -> dict:
    n = int(seconds / period)
    late = np.zeros(n)
    t0 = time.monotonic()
    for k in range(n):
        due = t0 + k * period
        now = time.monotonic()
        if now < due:
            time.sleep(due - now)
        late[k] = (time.monotonic() - due) * 1e6
    return {"cycles": n, "p50_us": float(np.percentile(late, 50)),
            "p99_us": float(np.percentile(late, 99)), "p999_us": float(np.percentile(late, 99.9)),
            "max_us": float(late.max()), "over_700us": int((late > 700).sum()),
            "over_1000us": int((late > 1000).sum())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fifo", type=int, metavar="PRIO")
    args = ap.parse_args()
    if args.fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
    print(json.dumps({"sched": f"FIFO {args.fifo}" if args.fifo else "normal",
                      **measure(args.seconds)}))


if __name__ == "__main__":
    main()
