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
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.cpus import on_cpu

WARM_UP = 20  # round trips run and dropped first: the peer has just been forked


def _peer(to_peer_r: int, back_w: int, cpu: int) -> None:
    """Report the CPUs it runs on, then answer every byte until the pipe closes."""
    os.sched_setaffinity(0, {cpu})
    os.write(back_w, ",".join(map(str, sorted(os.sched_getaffinity(0)))).encode() + b"\n")
    while os.read(to_peer_r, 1):
        os.write(back_w, b"a")


def _read_line(fd: int) -> bytes:
    line = b""
    while not line.endswith(b"\n"):
        got = os.read(fd, 1)
        if not got:
            break
        line += got
    return line


def round_trips(loop_cpu: int, peer_cpu: int, trips: int, period: float) -> dict:
    """µs of a one-byte pipe round trip, the caller on ``loop_cpu`` and the peer on
    ``peer_cpu``, one round trip per ``period`` (idle in between), and the CPUs each process
    was on. Raises RuntimeError if the peer fails or stops answering."""
    to_peer_r, to_peer_w = os.pipe()
    back_r, back_w = os.pipe()
    pid = os.fork()
    if pid == 0:
        status = 0
        try:
            os.close(to_peer_w)  # else the pipe never reads as closed
            os.close(back_r)
            _peer(to_peer_r, back_w, peer_cpu)
        except BaseException:
            traceback.print_exc()
            status = 1
        finally:
            os._exit(status)
    os.close(to_peer_r)
    os.close(back_w)
    rt = np.zeros(WARM_UP + trips)
    try:
        report = _read_line(back_r)
        if not report.endswith(b"\n"):
            raise RuntimeError(f"the peer on CPU {peer_cpu} ended before it answered")
        peer_affinity = [int(c) for c in report.decode().split(",")]
        with on_cpu(loop_cpu):
            loop_affinity = sorted(os.sched_getaffinity(0))
            t0 = time.monotonic()
            for k in range(len(rt)):
                due = t0 + k * period
                now = time.monotonic()
                if now < due:
                    time.sleep(due - now)
                t = time.perf_counter()
                os.write(to_peer_w, b"q")
                if os.read(back_r, 1) != b"a":
                    raise RuntimeError(f"the peer on CPU {peer_cpu} stopped answering")
                rt[k] = (time.perf_counter() - t) * 1e6
    finally:
        os.close(to_peer_w)
        _, status = os.waitpid(pid, 0)
        os.close(back_r)
    if status != 0:
        raise RuntimeError(f"the peer on CPU {peer_cpu} exited with status {status}")
    rt = rt[WARM_UP:]
    return {"loop_cpu": loop_cpu, "peer_cpu": peer_cpu, "loop_affinity": loop_affinity,
            "peer_affinity": peer_affinity, "trips": trips,
            "p50_us": float(np.percentile(rt, 50)), "p90_us": float(np.percentile(rt, 90)),
            "p99_us": float(np.percentile(rt, 99)), "max_us": float(rt.max())}


def measure(trips: int = 5000, period: float = 0.0005) -> dict[str, dict]:
    """The round trip on one CPU and across two: the caller's second allowed CPU (CPU 1 on
    this machine) with itself and with its first (CPU 0); with one CPU allowed, only the
    first."""
    cpus = sorted(os.sched_getaffinity(0))
    loop = cpus[1] if len(cpus) > 1 else cpus[0]
    out = {"same_cpu": round_trips(loop, loop, trips, period)}
    if len(cpus) > 1:
        out["two_cpus"] = round_trips(loop, cpus[0], trips, period)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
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
