"""What it costs this machine to wake another process: a pipe round trip between two processes
on one CPU and on two, with the CPUs idle between round trips as they are between cycles.

    python bench/wakeup.py [--trips 5000] [--rate 2000] [--fifo PRIO] [--json FILE]

Every cycle of sarcd against a drive emulator is such a round trip (the request wakes the
emulator, its answer wakes sarcd). A process woken on another CPU needs that CPU woken first,
and in a virtual machine an idle virtual CPU is woken through the hypervisor: on these
machines that costs more than the whole cycle's own work. The figures are the floor under the
"collect" phase of bench/axes.py's cases for each placement (``--placement``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def round_trips(loop_cpu: int, peer_cpu: int, trips: int, period: float) -> dict[str, float]:
    """µs of a one-byte pipe round trip, the caller on ``loop_cpu`` and the peer on
    ``peer_cpu``, one round trip per ``period`` (idle in between)."""
    to_peer_r, to_peer_w = os.pipe()
    back_r, back_w = os.pipe()
    every_cpu = os.sched_getaffinity(0)
    pid = os.fork()
    if pid == 0:  # the peer: answer every byte until the pipe closes
        try:
            os.close(to_peer_w)  # else the pipe never reads as closed
            os.close(back_r)
            os.sched_setaffinity(0, {peer_cpu})
            while os.read(to_peer_r, 1):
                os.write(back_w, b"a")
        finally:
            os._exit(0)
    os.close(to_peer_r)
    os.close(back_w)
    rt = np.zeros(trips)
    try:
        os.sched_setaffinity(0, {loop_cpu})
        t0 = time.monotonic()
        for k in range(trips):
            due = t0 + k * period
            now = time.monotonic()
            if now < due:
                time.sleep(due - now)
            t = time.perf_counter()
            os.write(to_peer_w, b"q")
            os.read(back_r, 1)
            rt[k] = (time.perf_counter() - t) * 1e6
    finally:
        os.sched_setaffinity(0, every_cpu)
        os.close(to_peer_w)
        os.waitpid(pid, 0)
        os.close(back_r)
    return {"loop_cpu": loop_cpu, "peer_cpu": peer_cpu, "trips": trips,
            "p50_us": float(np.percentile(rt, 50)), "p90_us": float(np.percentile(rt, 90)),
            "p99_us": float(np.percentile(rt, 99)), "max_us": float(rt.max())}


def measure(trips: int = 5000, period: float = 0.0005) -> dict[str, dict[str, float]]:
    """The round trip on one CPU (1 and 1) and across two (1 and 0); on a one-CPU machine only
    the first."""
    cpus = sorted(os.sched_getaffinity(0))
    loop = cpus[1] if len(cpus) > 1 else cpus[0]
    out = {"same_cpu": round_trips(loop, loop, trips, period)}
    if len(cpus) > 1:
        out["two_cpus"] = round_trips(loop, cpus[0], trips, period)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trips", type=int, default=5000)
    ap.add_argument("--rate", type=float, default=2000.0, help="round trips per second")
    ap.add_argument("--fifo", type=int, metavar="PRIO",
                    help="SCHED_FIFO priority of both processes (root)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures to FILE")
    args = ap.parse_args()
    if args.fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
    out = {"sched": f"FIFO {args.fifo}" if args.fifo else "normal", "rate_hz": args.rate,
           **measure(args.trips, 1.0 / args.rate)}
    for name in ("same_cpu", "two_cpus"):
        if name in out:
            r = out[name]
            print(f"{name}: round trip p50 {r['p50_us']:.0f} p90 {r['p90_us']:.0f} "
                  f"p99 {r['p99_us']:.0f} max {r['max_us']:.0f} us", file=sys.stderr)
    print(json.dumps(out))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
