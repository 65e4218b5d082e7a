"""The paper's scenario through an emulated ODrive, two processes, both sampling modes.

    python bench/odrive_link.py [--duration 10] [--rate 1000] [--modes streamed rtr]
                                [--bus netns-udp|vcan] [--plant-rate HZ] [--rt-priority N]
                                [--json bench/results/odrive-link.json]

The link alone, without the daemon (bench/profiles.py runs sarcd itself): the host side is a plain
loop on absolute deadlines over ``sarcd.link.odrive.ODriveLink``: start_cycle -> collect (until
0.7 of the period) -> SARC step -> Set_Input_Torque, the command held on a miss, an overrun
skipping its slots. The drive is ``drive_emulator.odrive.ODriveAxis`` in its own process,
streaming estimates once a loop period (``streamed``) or answering RTRs (``rtr``). The bus is
python-can's udp_multicast inside a private network namespace (needs root), or SocketCAN vcan0
(``--bus vcan``: the CI guest runs it at 50 Hz). Printed and written:
the sim's sampled RMS e over [T/2, T] and each mode's, its ratio, misses, overruns and the latency
from estimate received to torque sent; a bare 1 kHz sleep loop is measured first as the floor.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

from drive_emulator.odrive import ODriveAxis, ODriveConfig  # noqa: E402
from sarcd import config  # noqa: E402
from sarcd.config import LoopConfig  # noqa: E402
from sarcd.control import trajectory  # noqa: E402
from sarcd.link.base import LinkError  # noqa: E402
from sarcd.link.odrive import ODriveLink, ODriveLinkConfig  # noqa: E402
from sarcd.rehearsal import rig, sim  # noqa: E402
from sarcd.results import metrics  # noqa: E402


def _fifo(prio: int | None) -> None:
    if prio:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except OSError as exc:
            print(f"SCHED_FIFO {prio} refused: {exc}", file=sys.stderr)


def open_bus(kind: str, host: bool = False):
    """The bus; the host's on udp_multicast drops its own frames coming back, as sarcd's does
    (it would take its own Set_Input_Torque for another host's); the drive copes alone."""
    import can

    from sarcd.host.bus import DropOwnEchoes

    if kind == "vcan":
        return can.Bus(interface="socketcan", channel="vcan0")
    bus = can.Bus(interface="udp_multicast", channel=rig.UDP_GROUP)
    return DropOwnEchoes(bus) if host else bus


def scenario(duration: float, rate: float, plant_rate: float | None) -> sim.Scenario:
    scn = replace(sim.load_scenario("paper"), duration=duration, control_rate_hz=rate)
    if plant_rate:
        scn = replace(scn, plant=replace(scn.plant, rate_hz=plant_rate))
    return scn


def serve(args: argparse.Namespace) -> None:
    """The drive process: one ODrive axis, node 0, on the paper's plant."""
    _fifo(args.rt_priority)
    scn = scenario(args.duration, args.rate, args.plant_rate)
    cfg = replace(ODriveConfig(), plant=scn.plant,
                  encoder_ms=1e3 / args.rate if args.serve == "streamed" else 0.0)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    bus = open_bus(args.bus)
    axis = ODriveAxis(bus, 0, cfg)
    axis.run(lambda: bool(stop), duration=args.duration + 30.0)
    bus.shutdown()
    sys.stdout.write(json.dumps({"counts": dict(axis.counts)}) + "\n")


def host(mode: str, scn: sim.Scenario, bus_kind: str, heartbeat_timeout: float) -> dict:
    ctrl = config.make_controller(scn)
    ref_of = trajectory.make(scn.trajectory)
    duration, rate = scn.duration, scn.control_rate_hz
    period = 1.0 / rate
    window = LoopConfig().feedback_window * period  # sarcd's default, from the request
    bus = open_bus(bus_kind, host=True)
    link = ODriveLink(bus, (0,), replace(ODriveLinkConfig(), sampling=mode,
                                         encoder_ms=1e3 / rate,
                                         heartbeat_timeout=heartbeat_timeout))
    n = round(duration * rate)
    t_rec, e_rec, lat = [], [], []
    misses = overruns = skipped = 0
    fault = None
    state = ctrl.initial()
    current = 0.0
    try:
        link.arm(timeout=rig.START_TIMEOUT_S)  # the drive process may still be starting
        t0 = time.monotonic() + 0.01
        k = 0
        while k <= n:
            due = t0 + k * period
            now = time.monotonic()
            if now < due:
                time.sleep(due - now)
            link.start_cycle(k)
            # From the request, as sarcd counts it (sarcd/daemon/core.py): a cycle that woke
            # late still gives the drive all of it.
            got = link.collect(time.monotonic() + window)
            s = got.get(0)
            if s is None:
                misses += 1
            elif s.fault is not None:
                fault = s.fault
                break
            else:
                t = k * period
                out = ctrl.step(state, t, s.q, s.qdot, ref_of(t))
                state, current = out.state, out.current
                t_rec.append(t)
                e_rec.append(out.e)
            link.command(0, current, True)
            if s is not None:
                lat.append((time.monotonic() - s.t_rx) * 1e6)
            k += 1
            late = int((time.monotonic() - (t0 + k * period)) / period)
            if late > 0:  # this cycle ran past the next deadline: skip, never burst
                overruns += 1
                skipped += late
                k += late
    except LinkError as exc:
        fault = (exc.kind, str(exc))
    finally:
        link.disarm()
        bus.shutdown()
    cols = {"t": np.array(t_rec), "q": np.array(e_rec), "qd": np.zeros(len(e_rec))}
    lat_a = np.array(lat) if lat else np.array([math.nan])
    return {"mode": mode, "cycles": len(t_rec) + misses, "misses": misses,
            "overruns": overruns, "skipped_slots": skipped, "fault": fault,
            "ran_s": t_rec[-1] if t_rec else 0.0,
            "rms_error_half": metrics.tracking(cols).get("rms_error_half", math.nan),
            "latency_us": {"p50": float(np.percentile(lat_a, 50)),
                           "p99": float(np.percentile(lat_a, 99)), "max": float(lat_a.max())},
            "bad_frames": dict(link.bad_frames), "send_errors": link.send_errors}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--modes", nargs="+", choices=("streamed", "rtr"),
                    default=["streamed", "rtr"])
    ap.add_argument("--rt-priority", type=int)
    ap.add_argument("--bus", choices=("netns-udp", "vcan"), default="netns-udp")
    ap.add_argument("--plant-rate", type=float, help="Hz; the paper's 20 kHz by default")
    ap.add_argument("--heartbeat-timeout", type=float, default=0.5,
                    help="s without a heartbeat before HeartbeatLost (the guest stalls longer)")
    ap.add_argument("--baseline-seconds", type=float, default=5.0,
                    help="the bare sleep loop's length; 0 skips it")
    ap.add_argument("--json", default=str(HERE / "results" / "odrive-link.json"))
    ap.add_argument("--serve", choices=("streamed", "rtr"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        serve(args)
        return 0
    if args.bus == "netns-udp" and os.environ.get(rig.INSIDE_ENV) != "1":
        if not rig.can_netns():
            print("needs root, unshare and ip for a private network namespace", file=sys.stderr)
            return 1
        cmd = rig.in_private_namespace([sys.executable, __file__, *sys.argv[1:]])
        return os.spawnvpe(os.P_WAIT, cmd[0], cmd, {**os.environ, rig.INSIDE_ENV: "1"})
    if args.bus == "netns-udp":
        rig.prepare_private_namespace()
    _fifo(args.rt_priority)
    out: dict = {"duration_s": args.duration, "rate_hz": args.rate, "bus": args.bus,
                 "plant_rate_hz": args.plant_rate, "rt_priority": args.rt_priority,
                 "modes": {}}
    if args.baseline_seconds > 0:
        base = [sys.executable, str(HERE / "sleep_baseline.py"), "--seconds",
                str(args.baseline_seconds)]
        if args.rt_priority:
            base += ["--fifo", str(args.rt_priority)]
        out["sleep_baseline"] = b = json.loads(subprocess.run(
            base, capture_output=True, text=True, timeout=60, check=True).stdout)
        print(f"bare 1 kHz sleep loop: lateness p99 {b['p99_us']:.0f} max {b['max_us']:.0f} "
              f"us, {b['over_1000us']} wake-ups > 1 ms in {b['cycles']}")
    scn = scenario(args.duration, args.rate, args.plant_rate)
    ref = metrics.tracking(sim.run(scn)["columns"])["rms_error_half"]
    out["sim_rms_error_half"] = ref
    print(f"sarc-sim sampled: RMS e [T/2, T] {ref:.3g} rad")
    for mode in args.modes:
        opt = ["--rt-priority", str(args.rt_priority)] if args.rt_priority else []
        if args.plant_rate:
            opt += ["--plant-rate", str(args.plant_rate)]
        drive = subprocess.Popen([sys.executable, __file__, "--serve", mode, "--duration",
                                  str(args.duration), "--rate", str(args.rate), "--bus",
                                  args.bus, *opt], stdout=subprocess.PIPE, text=True)
        try:
            # Bring-up waits for the drive's first heartbeat.
            res = host(mode, scn, args.bus, args.heartbeat_timeout)
        finally:
            drive.send_signal(signal.SIGTERM)
            stdout, _ = drive.communicate(timeout=30)
        res["drive"] = json.loads(stdout) if stdout.strip() else None
        res["rms_ratio_vs_sim"] = res["rms_error_half"] / ref
        out["modes"][mode] = res
        lat = res["latency_us"]
        print(f"{mode}: {res['cycles']} cycles, {res['misses']} missed, {res['overruns']} "
              f"overruns; RMS e [T/2, T] {res['rms_error_half']:.3g} rad "
              f"(x{res['rms_ratio_vs_sim']:.2f} sim); latency p50/p99/max "
              f"{lat['p50']:.0f}/{lat['p99']:.0f}/{lat['max']:.0f} us; "
              f"fault {res['fault']}; ran {res['ran_s']:.2f} s")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
