"""How long the drive-emulator takes to answer a Sync over the bus, against a bare peer.

    python bench/answer_time.py [--axes 2] [--rate 1000] [--seconds 8] [--rt-priority 50]
                                [--json FILE]

A loop with sarcd's schedule and no control law (on CPU 1; its peer on CPU 0, each SCHED_FIFO
at ``--rt-priority`` if given) sends the Sync, times each answer from the send, and disables
every node. Against ``drive-emulator --nodes 1..N`` (its answer: the wake-up, the plant run up
to the Sync, the frames) and then, in the same run, against bench/transport.py's peer, which
answers each Sync with N frames and no drive code: the transport's own round trip, the floor
under the emulator's. Reported in microseconds: the first and the last answer of a cycle,
p50/p90/p99, and the cycles that missed one (window: 0.6 of the period, sarcd's default; as
in sarcd, an answer already waiting when it closes still counts). Anything waiting before a
Sync is read and dropped first, so that a late answer never counts as the next cycle's. The
JSON names the tree whose emulator ran (each peer starts from this script's tree).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from bench import buses, transport  # noqa: E402
from bench.cpus import on_cpu  # noqa: E402
from sarcd.config import BusConfig, LoopConfig  # noqa: E402
from sarcd.daemon.loop import Deadlines  # noqa: E402
from sarcd.frames.native import Protocol  # noqa: E402
from sarcd.host.bus import open_bus  # noqa: E402
from sarcd.rehearsal import rig  # noqa: E402

LOOP_CPU, PEER_CPU = 1, 0
START_S = 60.0  # the first answer, Python start-up included (tens of seconds in the guest)
TREE = HERE.parent


def percentiles(us: list[float]) -> dict[str, float]:
    if not us:
        return {"p50": float("nan"), "p90": float("nan"), "p99": float("nan")}
    a = np.asarray(us)
    return {f"p{p}": round(float(np.percentile(a, p)), 1) for p in (50, 90, 99)}


def answers(bus: can.BusABC, peer: subprocess.Popen, sync: Callable[[int], can.Message],
            is_answer: Callable[[can.Message, int], bool], n: int, rate: float, seconds: float,
            disable: list[can.Message]) -> dict:
    """Sync, the N answers timed from the send, the disables; cycle after cycle."""
    period = 1.0 / rate
    window = LoopConfig().feedback_window * period
    started = time.monotonic()
    while True:  # until the peer answers: it may still be starting
        if peer.poll() is not None:
            raise RuntimeError(f"bench/answer_time.py: the peer exited ({peer.returncode}) "
                               "before it answered")
        if time.monotonic() - started > START_S:
            raise RuntimeError(f"bench/answer_time.py: no answer in {START_S:g} s")
        bus.send(sync(0))
        msg = bus.recv(timeout=0.05)
        if msg is not None and is_answer(msg, 0):
            break
    while bus.recv(timeout=0.05) is not None:
        pass
    first: list[float] = []
    last: list[float] = []
    missed = 0
    sched = Deadlines(period)
    sched.start()
    cycles = 0
    while sched.due() - sched.t0 < seconds:
        sched.wait()
        while bus.recv(timeout=0.0) is not None:  # last cycle's late answers: not this one's
            pass
        counter = cycles & 0xFF
        t0 = time.monotonic()
        bus.send(sync(counter))
        got: list[float] = []
        while len(got) < n:
            msg = bus.recv(timeout=max(0.0, t0 + window - time.monotonic()))
            if msg is None:
                break
            if is_answer(msg, counter):
                got.append((time.monotonic() - t0) * 1e6)
        if len(got) == n:
            first.append(got[0])
            last.append(got[-1])
        else:
            missed += 1
        for m in disable:
            bus.send(m)
        cycles += 1
        sched.finish()
    return {"cycles": cycles, "missed": missed, "overruns": sched.overruns,
            "first_us": percentiles(first), "last_us": percentiles(last)}


def peer_env(prio: int | None) -> Callable[[], None]:
    def place() -> None:
        if PEER_CPU in os.sched_getaffinity(0):
            os.sched_setaffinity(0, {PEER_CPU})
        if prio is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    return place


def stop(p: subprocess.Popen) -> None:
    try:
        p.wait(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


def against_emulator(bus: rig.Bus, n: int, rate: float, seconds: float,
                     prio: int | None) -> dict:
    proto = Protocol()
    nodes = list(range(1, n + 1))
    fb = proto["DriveFeedback"]
    fb_ids = {fb.frame_id(k) for k in nodes}
    emu = subprocess.Popen([*rig.tool("drive-emulator"), "--interface", bus.interface,
                            "--iface", bus.channel, "--nodes", ",".join(map(str, nodes))],
                           cwd=TREE, stderr=subprocess.DEVNULL, preexec_fn=peer_env(prio))
    syncs = [can.Message(arbitration_id=proto["Sync"].frame_id(0), is_extended_id=False,
                         data=proto["Sync"].encode({"Counter": c})) for c in range(256)]
    off = proto["CurrentCommand"].encode({"Current": 0.0, "Counter": 0, "Enable": 0})
    disable = [can.Message(arbitration_id=proto["CurrentCommand"].frame_id(k), data=off,
                           is_extended_id=False) for k in nodes]
    b = None
    try:
        b = open_bus(BusConfig(interface=bus.interface, channel=bus.channel), sorted(fb_ids))
        return answers(b, emu, syncs.__getitem__,
                       lambda m, c: m.arbitration_id in fb_ids and
                       fb.decode(bytes(m.data))["Counter"] == c, n, rate, seconds, disable)
    finally:
        if b is not None:
            b.shutdown()
        emu.terminate()
        stop(emu)


def against_bare_peer(bus: rig.Bus, n: int, rate: float, seconds: float,
                      prio: int | None) -> dict:
    peer = subprocess.Popen([sys.executable, transport.__file__, "--peer", str(n)],
                            cwd=TREE, stdout=subprocess.PIPE, text=True,
                            preexec_fn=peer_env(prio))
    ids = {transport.ANSWER + k for k in range(1, n + 1)}
    sync = can.Message(arbitration_id=transport.SYNC, data=bytes(1), is_extended_id=False)
    b = None
    try:
        b = transport.open_as_sarcd(bus, sorted(ids))
        if peer.stdout is None or peer.stdout.readline().strip() != "ready":
            raise RuntimeError("bench/answer_time.py: the bare peer did not start")
        return answers(b, peer, lambda _c: sync, lambda m, _c: m.arbitration_id in ids, n,
                       rate, seconds, [])
    finally:
        if b is not None:
            b.send(can.Message(arbitration_id=transport.STOP, is_extended_id=False))
            b.shutdown()
        else:
            peer.terminate()
        stop(peer)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--axes", type=int, default=2, help="drives answering each Sync")
    ap.add_argument("--rate", type=float, default=1000.0, help="Syncs per second")
    ap.add_argument("--seconds", type=float, default=8.0, help="measured time per peer")
    ap.add_argument("--rt-priority", type=int, metavar="PRIO",
                    help="SCHED_FIFO for the loop and its peer (default: normal)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures to FILE")
    args = ap.parse_args()
    if not 1 <= args.axes <= 15 or args.rate <= 0 or args.seconds <= 0:
        ap.error("--axes must be 1..15, --rate and --seconds > 0")
    bus = buses.pick("bench/answer_time.py")
    if args.rt_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        except (OSError, ValueError) as exc:  # a priority out of range, or no CAP_SYS_NICE
            ap.error(f"--rt-priority {args.rt_priority}: {exc}")
    cpus = os.sched_getaffinity(0)
    out: dict = {"bus": bus.interface, "axes": args.axes, "rate_hz": args.rate,
                 "rt_priority": args.rt_priority, "tree": str(TREE),
                 "cpus": {"loop": LOOP_CPU if LOOP_CPU in cpus else None,
                          "peer": PEER_CPU if PEER_CPU in cpus else None}}
    with on_cpu(out["cpus"]["loop"]):
        out["emulator"] = against_emulator(bus, args.axes, args.rate, args.seconds,
                                           args.rt_priority)
        out["bare_peer"] = against_bare_peer(bus, args.axes, args.rate, args.seconds,
                                             args.rt_priority)
    for who in ("emulator", "bare_peer"):
        r = out[who]
        print(f"{who:9s}: last answer p50/p90/p99 {r['last_us']['p50']:.0f}/"
              f"{r['last_us']['p90']:.0f}/{r['last_us']['p99']:.0f} us, first p50 "
              f"{r['first_us']['p50']:.0f} us, missed {r['missed']} of {r['cycles']}")
    print(json.dumps(out))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
