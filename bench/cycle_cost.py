"""sarcd's and the emulator's own CPU per cycle, with no transport and no scheduler noise.

    python bench/cycle_cost.py [--cases 1x2000 1x1000 2x1000] [--seconds 5] [--repeat 3]
                               [--json FILE]

The daemon and the drives run in one process on a simulated clock: ``time`` moves only when
the daemon sleeps to its next deadline, and a frame the daemon sends is handed to the drives at
once (their answers wait in the daemon's queue), so no frame is packed, copied by a kernel or
waited for. What is left is our code: the link's encode and decode, the law, the axis, the
record, the telemetry, and on the drive's side the plant and its frames. The drives' share is
timed around their handling and subtracted from the daemon's loop. The least of ``--repeat``
runs is reported: on a shared machine, anything above it is someone else's.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import can

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from drive_emulator.bank import DriveBank  # noqa: E402
from drive_emulator.config import EmulatorConfig  # noqa: E402
from drive_emulator.node import DriveNode  # noqa: E402
from sarcd.daemon import Daemon, DaemonConfig  # noqa: E402
from sarcd.daemon.settings import AxisConfig  # noqa: E402
from sarcd.frames.native import Protocol  # noqa: E402


class SimClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Queue(can.BusABC):
    """One side of the bus: what the other side sent, in order, never waited for."""

    def __init__(self) -> None:
        self.inbox: collections.deque[can.Message] = collections.deque()
        self.peer: Queue | None = None
        self.on_send = lambda msg: None
        super().__init__(channel="cycle-cost")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        assert self.peer is not None
        self.peer.inbox.append(msg)
        self.on_send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.inbox.popleft() if self.inbox else None), False


def run(n_axes: int, rate: float, seconds: float) -> dict[str, float]:
    clock = SimClock()
    daemon_side, drive_side = Queue(), Queue()
    daemon_side.peer, drive_side.peer = drive_side, daemon_side
    nodes = [DriveNode(drive_side, replace(EmulatorConfig(), bus=replace(
        EmulatorConfig().bus, node_id=n)), Protocol(node_id=n), clock)
        for n in range(1, n_axes + 1)]
    bank = DriveBank(nodes, clock)
    drive_cpu = [0.0]

    def deliver(msg: can.Message) -> None:  # the drives answer before the daemon reads
        t = time.process_time()
        got = drive_side.inbox.popleft()
        for node in bank._targets(got.arbitration_id):
            node.handle(got, clock())
        drive_cpu[0] += time.process_time() - t

    def sleep(dt: float) -> None:
        clock.t += dt
        t = time.process_time()
        for node in nodes:
            node.tick(clock())
        drive_cpu[0] += time.process_time() - t

    daemon_side.on_send = deliver
    cfg = DaemonConfig()
    cfg = replace(cfg, loop=replace(cfg.loop, rate_hz=rate),
                  axes=tuple(AxisConfig(node_id=n) for n in range(1, n_axes + 1)))
    d = Daemon(daemon_side, cfg, clock=clock, sleep=sleep)
    rc = d.run(duration=seconds)
    cycles = max(d.cycles, 1)
    own = d.cpu_loop_s - drive_cpu[0]
    return {"rc": rc, "cycles": d.cycles, "sarcd_us_per_cycle": 1e6 * own / cycles,
            "sarcd_us_per_axis_per_cycle": 1e6 * own / cycles / n_axes,
            "emulator_us_per_cycle": 1e6 * drive_cpu[0] / cycles,
            "emulator_pct_of_a_core": 100.0 * drive_cpu[0] / seconds}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+", default=["1x2000", "1x1000", "2x1000"])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per run")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    out: dict = {"seconds": args.seconds, "repeat": args.repeat, "cases": {}}
    for case in args.cases:
        n_axes, rate = int(case.split("x")[0]), float(case.split("x")[1])
        runs = [run(n_axes, rate, args.seconds) for _ in range(args.repeat)]
        best = min(runs, key=lambda r: r["sarcd_us_per_cycle"])
        best["emulator_us_per_cycle"] = min(r["emulator_us_per_cycle"] for r in runs)
        best["emulator_pct_of_a_core"] = min(r["emulator_pct_of_a_core"] for r in runs)
        out["cases"][case] = best
        print(f"{n_axes} axes at {rate:g} Hz: sarcd {best['sarcd_us_per_cycle']:.1f} us/cycle "
              f"({best['sarcd_us_per_axis_per_cycle']:.1f} per axis), emulator "
              f"{best['emulator_us_per_cycle']:.1f} us/cycle "
              f"({best['emulator_pct_of_a_core']:.1f} % of a core), {best['cycles']} cycles, "
              f"exit {best['rc']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
