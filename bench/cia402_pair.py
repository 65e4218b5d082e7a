"""The paper's scenario over the `cia402` link alone (no daemon): two processes, udp_multicast in
a private network namespace. bench/profiles.py runs the same through sarcd itself.

    sudo python bench/cia402_pair.py [--rate 1000] [--duration 10] [--nodes 1] [--json FILE]
        [--plant-rate HZ] [--interface socketcan --channel vcan0]

The master process runs the SARC law of config/paper.yaml on Cia402Link's seam (SYNC, TPDOs,
law, RPDO) on absolute deadlines (sarcd.daemon.loop.Deadlines); the drive process serves the
emulated CiA 402 drives with the paper's plant. Missed feedback holds the last command, as
sarcd does. It prints the RMS error over [T/2, T] next to `sarc-sim` sampled with and without
the one-cycle command delay (bench/cia402_delay.py), with the loop's own counts (cycles,
overruns, skipped slots, missed samples), and writes JSON (default bench/results/cia402_pair.json).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.cia402_delay import run as sim_run  # noqa: E402
from drive_emulator.cia402 import Cia402Config, Cia402Drive, serve  # noqa: E402
from sarcd import config  # noqa: E402
from sarcd.config import BusConfig, LoopConfig  # noqa: E402
from sarcd.control import trajectory  # noqa: E402
from sarcd.daemon.loop import Deadlines  # noqa: E402
from sarcd.host.bus import open_bus  # noqa: E402
from sarcd.host.rt import freeze_heap  # noqa: E402
from sarcd.link.base import LinkError  # noqa: E402
from sarcd.link.cia402 import Cia402Link, Cia402LinkConfig  # noqa: E402
from sarcd.rehearsal import rig, sim  # noqa: E402


def scenario(rate: float, duration: float, plant_rate: float) -> sim.Scenario:
    paper = sim.load_scenario("paper")
    return replace(paper, control_rate_hz=rate, duration=duration,
                   plant=replace(paper.plant, rate_hz=plant_rate))


def drive_role(bus_cfg: BusConfig, nodes: int, duration: float, plant_rate: float,
               sync_timeout_ms: float) -> int:
    scn = scenario(1.0, duration, plant_rate)
    bus = open_bus(bus_cfg)
    cfg = Cia402Config(sync_timeout_ms=sync_timeout_ms)
    drives = [Cia402Drive(bus, n, cfg, scn.plant) for n in range(1, nodes + 1)]
    freeze_heap()
    stop_at = time.monotonic() + duration
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    try:
        serve(bus, drives, lambda: bool(stopping) or time.monotonic() > stop_at)
    finally:
        bus.shutdown()
    return 0


def master_role(bus_cfg: BusConfig, args: argparse.Namespace) -> dict:
    rate, duration, nodes = args.rate, args.duration, args.nodes
    paper = sim.load_scenario("paper")
    period = 1.0 / rate
    window = LoopConfig().feedback_window * period  # sarcd's default, from the request
    bus = open_bus(bus_cfg)
    link = Cia402Link(bus, range(1, nodes + 1), period,
                      Cia402LinkConfig(sdo_timeout=args.sdo_timeout))
    ctrl = config.make_controller(paper)
    ref_of = trajectory.make(paper.trajectory)
    states = {n: ctrl.initial() for n in link.nodes}
    errors: dict[int, list[float]] = {n: [] for n in link.nodes}
    missed, fault = 0, None
    sched = Deadlines(period)
    try:
        link.arm(args.arm_timeout)
        freeze_heap()
        sched.start()
        while sched.k * period <= duration:
            sched.wait()
            t = sched.k * period
            link.start_cycle(sched.k)
            samples = link.collect(time.monotonic() + window)  # from the SYNC, as sarcd does
            missed += len(link.nodes) - len(samples)
            for n, s in samples.items():
                if s.fault:
                    fault = s.fault
                    break
                out = ctrl.step(states[n], t, s.q, s.qdot, ref_of(t))
                states[n] = out.state
                link.command(n, out.current, True)
                if t >= duration / 2:
                    errors[n].append(out.e)
            if fault:
                break
            sched.finish()
    except LinkError as exc:
        fault = (exc.kind, str(exc))
    finally:
        link.disarm()
        bus.shutdown()
    rms = {n: math.sqrt(sum(e * e for e in es) / len(es)) if es else math.nan
           for n, es in errors.items()}
    return {"rate_hz": rate, "duration_s": duration, "nodes": nodes, "cycles": sched.k,
            "overruns": sched.overruns, "skipped_slots": sched.skipped, "missed_samples": missed,
            "fault": fault, "rms_error_half": rms, "bad_frames": dict(link.bad_frames),
            "wake_lateness_us": sched.lateness.summary(), "jitter_us": sched.jitter.summary()}


def inside(args: argparse.Namespace, bus_cfg: BusConfig) -> int:
    if bus_cfg.interface == "udp_multicast":
        rig.prepare_private_namespace()
    drive = subprocess.Popen([sys.executable, "-m", "bench.cia402_pair", "--role", "drive",
                              *bus_args(bus_cfg), "--nodes", str(args.nodes), "--duration",
                              str(args.duration + 10 + args.arm_timeout), "--plant-rate",
                              str(args.plant_rate), "--sync-timeout-ms",
                              str(args.sync_timeout_ms)], cwd=ROOT)
    try:
        time.sleep(1.0)  # the drive boots (its boot-up may be missed: the heartbeat follows)
        out = master_role(bus_cfg, args)
    finally:
        drive.send_signal(signal.SIGTERM)
        drive.wait(10)
    scn = scenario(args.rate, args.duration, args.plant_rate)
    out["plant_rate_hz"] = args.plant_rate
    out["sim_rms_error_half"] = {"no_delay": sim_run(scn, 0, True)["rms_error_half"],
                                 "one_cycle_delay": sim_run(scn, 1, True)["rms_error_half"]}
    ref = out["sim_rms_error_half"]
    for n, r in out["rms_error_half"].items():
        print(f"node {n}: RMS e [T/2,T] {r:.3e} rad = x{r / ref['one_cycle_delay']:.2f} the sim "
              f"with the delay, x{r / ref['no_delay']:.2f} without")
    print(f"cycles {out['cycles']} overruns {out['overruns']} skipped {out['skipped_slots']} "
          f"missed samples {out['missed_samples']} fault {out['fault']}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2, default=str) + "\n")
    print(f"wrote {args.json}")
    return 0 if out["fault"] is None else 1


def bus_args(bus_cfg: BusConfig) -> list[str]:
    return ["--interface", bus_cfg.interface, "--channel", bus_cfg.channel]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--nodes", type=int, default=1)
    ap.add_argument("--plant-rate", type=float, default=20000.0,
                    help="plant integration rate (Hz); each node's plant runs in real time")
    ap.add_argument("--json", default=str(ROOT / "bench" / "results" / "cia402_pair.json"))
    ap.add_argument("--sync-timeout-ms", type=float, default=100.0,
                    help="the drives' SYNC watch (100 ms: this VM stalls a process for up "
                         "to 35 ms, README 'Buses')")
    ap.add_argument("--arm-timeout", type=float, default=5.0, help="bring-up wait per node (s)")
    ap.add_argument("--sdo-timeout", type=float, default=0.3, help="SDO response timeout (s)")
    ap.add_argument("--interface", default="udp_multicast",
                    help="python-can interface; udp_multicast runs in a private netns, "
                         "socketcan (e.g. vcan0 in the CI guest) as it is")
    ap.add_argument("--channel", default=rig.UDP_GROUP)
    ap.add_argument("--role", choices=("outside", "inside", "drive"), default="outside")
    args = ap.parse_args()
    bus_cfg = BusConfig(interface=args.interface, channel=args.channel)
    if args.role == "drive":
        return drive_role(bus_cfg, args.nodes, args.duration, args.plant_rate,
                          args.sync_timeout_ms)
    if args.role == "inside" or args.interface != "udp_multicast":
        return inside(args, bus_cfg)
    if not rig.can_netns():
        print("needs root, unshare and ip for a private network namespace", file=sys.stderr)
        return 2
    argv = [sys.executable, "-m", "bench.cia402_pair", "--role", "inside", *bus_args(bus_cfg),
            "--rate",
            str(args.rate), "--duration", str(args.duration), "--nodes", str(args.nodes),
            "--plant-rate", str(args.plant_rate), "--sync-timeout-ms", str(args.sync_timeout_ms),
            "--arm-timeout", str(args.arm_timeout), "--sdo-timeout", str(args.sdo_timeout),
            "--json", args.json]
    return subprocess.run(rig.in_private_namespace(argv), cwd=ROOT).returncode


if __name__ == "__main__":
    sys.exit(main())
