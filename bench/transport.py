"""The bus's own CPU cost, with none of sarcd's code: bare python-can send/recv loops.

    python bench/transport.py [--axes 1] [--rate 2000] [--seconds 5] [--pipelined] [--json FILE]

``frame_costs``: two buses in one process; one sends, then receives each frame back
(udp_multicast hands a sender its own datagrams); the CPU time of a ``send`` and of a ``recv``
of a waiting frame. ``bare_cycle``: sarcd's cycle with nothing of sarcd in it, against a peer
process that answers like the drives: sleep to the next deadline, send a Sync-sized frame,
wait for the N answers, send N command frames. Both ends open the bus as sarcd and the
emulator do (``open_bus`` with their receive IDs: on udp_multicast our own echoes and other
IDs dropped in the kernel). Its CPU per cycle (sleeping, waking on a frame, sending and
receiving) is the floor of sarcd's CPU per cycle on this transport; bench/axes.py measures it
in the same run and subtracts it. udp_multicast runs in a
private network namespace.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from bench import buses  # noqa: E402
from bench.cpus import on_cpu  # noqa: E402
from sarcd.config import BusConfig, LoopConfig  # noqa: E402
from sarcd.daemon.loop import Deadlines  # noqa: E402
from sarcd.host.bus import open_bus  # noqa: E402
from sarcd.rehearsal import rig  # noqa: E402

BATCH = 50  # frames in flight at once: well inside a socket's receive buffer
SYNC, ANSWER, COMMAND, STOP = 0x080, 0x180, 0x200, 0x7F0  # the answer and command IDs + node


def frame_costs(bus: rig.Bus, frames: int = 20000) -> dict[str, float]:
    """CPU microseconds per ``send`` and per ``recv`` of a frame already waiting."""
    tx = can.Bus(interface=bus.interface, channel=bus.channel)
    peer = can.Bus(interface=bus.interface, channel=bus.channel)
    echoes = bus.interface == "udp_multicast"  # SocketCAN does not hand a frame back
    rx = tx if echoes else peer
    msg = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
    cpu = time.process_time
    t_send = t_recv = 0.0
    sent = received = 0
    try:
        while sent < frames:
            for _ in range(BATCH):
                t = cpu()
                tx.send(msg, timeout=0.001)
                t_send += cpu() - t
            sent += BATCH
            for _ in range(BATCH):
                t = cpu()
                got = rx.recv(timeout=0.1)
                t_recv += cpu() - t
                received += got is not None
            if echoes:
                while peer.recv(timeout=0.0) is not None:
                    pass
    finally:
        tx.shutdown()
        peer.shutdown()
    return {"frames": sent, "received": received, "send_us": 1e6 * t_send / sent,
            "recv_us": 1e6 * t_recv / max(received, 1)}


def open_as_sarcd(bus: rig.Bus, receive_ids: list[int]) -> can.BusABC:
    return open_bus(BusConfig(interface=bus.interface, channel=bus.channel), receive_ids)


def peer(bus: rig.Bus, n_axes: int) -> None:
    """Answer each Sync with one frame per axis, until the STOP frame."""
    b = open_as_sarcd(bus, [SYNC, STOP, *(COMMAND + n for n in range(1, n_axes + 1))])
    answers = [can.Message(arbitration_id=ANSWER + n, data=bytes(8), is_extended_id=False)
               for n in range(1, n_axes + 1)]
    print("ready", flush=True)
    try:
        while True:
            msg = b.recv(timeout=5.0)
            if msg is None or msg.arbitration_id == STOP:
                return
            if msg.arbitration_id == SYNC:
                for a in answers:
                    b.send(a, timeout=0.001)
    finally:
        b.shutdown()


def bare_cycle(bus: rig.Bus, n_axes: int, rate: float, seconds: float,
               cpus: tuple[int, int] | None = None,
               pipelined: bool = False) -> dict[str, float | str]:
    """CPU microseconds per cycle of sarcd's frame pattern with no sarcd code, and how many
    cycles got all their answers within the period; ``cpus``: the loop's CPU and the peer's,
    as bench/axes.py places sarcd and the emulator. ``pipelined``: not sarcd's cycle but the
    one that wakes once a period (as an EtherCAT master does, and sarcd with ``loop.pipelined``):
    take the answers to the last period's Sync that have come, without waiting, send the
    commands and the next Sync, sleep; it costs the loop a period of feedback delay."""
    p = subprocess.Popen([sys.executable, __file__, "--peer", str(n_axes)],
                         stdout=subprocess.PIPE, text=True,
                         preexec_fn=None if cpus is None else
                         lambda: os.sched_setaffinity(0, {cpus[1]}))
    b = open_as_sarcd(bus, [ANSWER + n for n in range(1, n_axes + 1)])
    try:
        if p.stdout is None or p.stdout.readline().strip() != "ready":
            raise RuntimeError("bench/transport.py: the peer did not start")
        period = 1.0 / rate
        window = LoopConfig().feedback_window * period  # sarcd's default, from the request
        sync = can.Message(arbitration_id=SYNC, data=bytes(1), is_extended_id=False)
        commands = [can.Message(arbitration_id=COMMAND + n, data=bytes(8), is_extended_id=False)
                    for n in range(1, n_axes + 1)]
        answer_ids = {ANSWER + n for n in range(1, n_axes + 1)}
        with on_cpu(None if cpus is None else cpus[0]):
            sched = Deadlines(period)  # sarcd's scheduler: the same overrun and skip rule
            sched.start()
            cycles = complete = 0
            cpu0 = time.process_time()
            pending = False  # pipelined: a Sync went out at the end of the last cycle
            while sched.due() - sched.t0 < seconds:
                sched.wait()
                got = 0
                if pending:
                    deadline, pending = time.monotonic(), False
                else:
                    b.send(sync, timeout=period)
                    deadline = time.monotonic() + window
                while got < n_axes:
                    msg = b.recv(timeout=max(0.0, deadline - time.monotonic()))
                    if msg is None:
                        break
                    got += msg.arbitration_id in answer_ids
                cycles += 1
                complete += got == n_axes
                for c in commands:
                    b.send(c, timeout=period)
                if pipelined:
                    b.send(sync, timeout=period)
                    pending = True
                sched.finish()
            cpu = time.process_time() - cpu0
        b.send(can.Message(arbitration_id=STOP, is_extended_id=False))
    finally:
        b.shutdown()
        p.wait(timeout=10)
    slots = cycles + sched.skipped
    return {"cycle": "pipelined" if pipelined else "same-cycle", "axes": n_axes,
            "rate_hz": rate, "cycles": cycles,
            "missed_answers": cycles - complete, "overruns": sched.overruns,
            "overrun_pct": 100.0 * sched.overruns / max(slots, 1),
            "cpu_us_per_cycle": 1e6 * cpu / max(cycles, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20000, help="frames of the per-frame loop")
    ap.add_argument("--axes", type=int, default=1)
    ap.add_argument("--rate", type=float, default=2000.0)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--pipelined", action="store_true",
                    help="also the cycle that wakes once a period (answers read a period late)")
    ap.add_argument("--peer", type=int, metavar="N", help=argparse.SUPPRESS)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    if args.peer is not None:  # started by bare_cycle, already inside the namespace
        peer(rig.VCAN if rig.have_vcan() else rig.UDP, args.peer)
        return 0
    bus = buses.pick("bench/transport.py")
    out: dict = {"bus": bus.interface, "per_frame": frame_costs(bus, args.frames),
                 "cycle": bare_cycle(bus, args.axes, args.rate, args.seconds)}
    if args.pipelined:
        out["pipelined"] = bare_cycle(bus, args.axes, args.rate, args.seconds, pipelined=True)
    print(json.dumps(out))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
