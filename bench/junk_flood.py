"""Traffic that is not ours on the bus: the paper run quiet, then beside a flooder, compared.

    python bench/junk_flood.py [--rate 1000] [--duration 10] [--junk-rate 1750] [--repeat 1]
                               [--json bench/results/junk-flood.json]

One sarcd and one drive-emulator (node 1, the paper's reference), as bench/axes.py runs them,
over vcan0 where it exists (brought up here if the kernel has the vcan module, as in the vcan
guest), else udp_multicast in a private network namespace (root). Each run pair is quiet, then
flooded: a third process sends ``--junk-rate`` frames a second on random standard IDs that no
DBC message uses, with random lengths 0..8 and random data, paced to absolute deadlines.
The junk's worst-case share of the bus is printed and refused above a fifth. On SocketCAN,
sarcd's and the emulator's kernel receive filters keep the junk out of both processes; on
udp_multicast every datagram reaches every socket and python-can filters in user space. The
bare sleep loop's floor (bench/sleep_baseline.py) is measured first, in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import yaml

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from bench import buses  # noqa: E402
from bench.sleep_baseline import measure  # noqa: E402
from sarcd.cli.common import write_json  # noqa: E402
from sarcd.frames.native import NODE_MASK, Protocol  # noqa: E402
from sarcd.inspect.busstats import worst_case_bits  # noqa: E402
from sarcd.rehearsal import rig  # noqa: E402

MAX_JUNK_SHARE = 0.2  # of the bitrate, worst-case stuffing
BITRATE = 1_000_000


def junk_ids() -> list[int]:
    """Standard IDs whose function code no DBC message has: nobody's frames, any node."""
    ours = set(Protocol().by_function)
    return [i for i in range(0x800) if i & ~NODE_MASK not in ours]


def junk_load_pct(rate: float) -> float:
    """Worst-case share of the bitrate at ``rate`` frames/s of lengths uniform over 0..8."""
    bits = sum(worst_case_bits(n) for n in range(9)) / 9
    return 100.0 * rate * bits / BITRATE


def flood(bus: rig.Bus, rate: float, seed: int) -> None:
    """Send junk until SIGTERM; print the count sent at the end."""
    rng = random.Random(seed)
    ids = junk_ids()
    b = can.Bus(interface=bus.interface, channel=bus.channel)
    sent = failed = 0
    period = 1.0 / rate
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda signum, _frame: stop.append(signum))
    print("ready", flush=True)
    t0 = time.monotonic()
    try:
        while not stop:
            due = t0 + sent * period
            now = time.monotonic()
            if now < due:
                time.sleep(due - now)
            n = rng.randint(0, 8)
            msg = can.Message(arbitration_id=rng.choice(ids), is_extended_id=False,
                              data=rng.randbytes(n))
            try:
                b.send(msg, timeout=0.01)
            except can.CanError:
                failed += 1
            sent += 1
    finally:
        b.shutdown()
        print(json.dumps({"sent": sent, "failed": failed,
                          "rate_hz": sent / max(time.monotonic() - t0, 1e-9)}), flush=True)


def run_once(bus: rig.Bus, rate: float, duration: float, junk_rate: float | None, seed: int,
             out: Path, guest: bool) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    sarcd = {"loop": {"max_missed_feedback": 100}}  # as config/sarcd-vm.yaml: the run lasts
    # A 200 ms watchdog, as tests/vcan/emulator-guest.yaml: a stall of this shared VM that
    # trips the 50 ms default would end the run before the flood has had its 10 s.
    emu: dict = {"drive": {"watchdog_ms": 200.0}}
    if guest:  # the emulated guest is ~10x slower: it cannot integrate 20 kHz in real time
        emu["plant"] = {"rate_hz": 1000.0}
    (out / "sarcd.yaml").write_text(yaml.safe_dump(sarcd))
    (out / "emulator.yaml").write_text(yaml.safe_dump(emu))
    flooder = None
    if junk_rate:
        flooder = subprocess.Popen([sys.executable, __file__, "--flood", str(junk_rate),
                                    "--seed", str(seed)], stdout=subprocess.PIPE, text=True)
        if flooder.stdout is None or flooder.stdout.readline().strip() != "ready":
            raise RuntimeError("bench/junk_flood.py: the flooder did not start")
    try:
        res = rig.run_pair(bus, out, duration,
                           ["--rate", str(rate), "--config", str(out / "sarcd.yaml")],
                           ["--config", str(out / "emulator.yaml")], record=False)
    finally:
        junk: dict = {}
        if flooder is not None:
            flooder.terminate()
            tail, _ = flooder.communicate(timeout=10)
            junk = json.loads(tail.strip().splitlines()[-1]) if tail.strip() else {}
    s = res["summary"]
    slots = s["cycles"] + s["skipped_slots"]
    emu_out = res["emulator"]
    return {"cycles": s["cycles"], "overruns": s["overruns"],
            "overrun_pct": 100.0 * s["overruns"] / max(slots, 1),
            "missed_feedback": s["missed_feedback"], "latency_us": s["latency_us"],
            "cpu_us_per_cycle": 1e6 * s["cpu_loop_s"] / max(s["cycles"], 1),
            "cpu_pct_emulator": 100.0 * emu_out.get("cpu_s", float("nan")) /
            max(emu_out.get("wall_s", duration), 1e-9),
            "sarcd_bad_frames": s["bad_frames"], "emulator_frames": emu_out.get("frames", {}),
            "faults": s["faults"], "rms_error_half": s.get("rms_error_half"), "junk": junk}


def bring_up_vcan() -> None:
    """vcan0 as tests/vcan/inside.sh makes it, where the kernel has the module (the guest);
    elsewhere the first step fails (or its tool is not installed) and the run goes to
    udp_multicast."""
    if os.geteuid() != 0:
        return
    for cmd in (["modprobe", "vcan"], ["ip", "link", "add", "dev", "vcan0", "type", "vcan"],
                ["ip", "link", "set", "up", "vcan0"]):
        try:
            if subprocess.run(cmd, capture_output=True).returncode != 0:
                return
        except FileNotFoundError:
            return


def in_emulated_guest() -> bool:
    """The vcan guest of tests/vcan (virtme-ng, software emulation, ~10x slower)."""
    try:
        return "virtme" in Path("/proc/cmdline").read_text()
    except OSError:
        return False


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=1000.0, help="sarcd's loop rate (Hz)")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--junk-rate", type=float, default=1750.0, help="junk frames per second")
    ap.add_argument("--repeat", type=int, default=1, help="quiet/flooded pairs of runs")
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--flood", type=float, metavar="HZ", help=argparse.SUPPRESS)
    ap.add_argument("--json", default=str(HERE / "results" / "junk-flood.json"))
    args = ap.parse_args()
    if args.flood is not None:  # the flooder process, started by run_once
        flood(rig.VCAN if rig.have_vcan() else rig.UDP, args.flood, args.seed)
        return 0
    load = junk_load_pct(args.junk_rate)
    if load > 100.0 * MAX_JUNK_SHARE:
        sys.exit(f"bench/junk_flood.py: {args.junk_rate:g} junk frames/s take up to {load:.0f} % "
                 f"of {BITRATE} bit/s, above a fifth")
    guest = in_emulated_guest()
    if guest:  # starting a process there took over sarc-rig's 90 s on a loaded host
        rig.START_TIMEOUT_S = 600.0
    if not rig.have_vcan():
        bring_up_vcan()
    bus = buses.pick("bench/junk_flood.py")
    floor = measure(5.0, 1.0 / args.rate)
    print(f"{bus.interface}{' in the emulated guest' if guest else ''}: floor at {args.rate:g} "
          f"Hz {floor['over_period_pct']:.2f} % wake-ups later than a period; junk "
          f"{args.junk_rate:g} frames/s, up to {load:.1f} % of the bus")
    runs: list[dict] = []
    for i in range(args.repeat):
        pair = {}
        for name, junk in (("quiet", None), ("flooded", args.junk_rate)):
            row = run_once(bus, args.rate, args.duration, junk, args.seed + i,
                           Path(args.json).resolve().with_name(f"{Path(args.json).stem}-{name}"),
                           guest)
            pair[name] = row
            print(f"{name}: overruns {row['overrun_pct']:.2f} %, missed {row['missed_feedback']},"
                  f" latency p99 {rig.figures(row['latency_us'])['p99']:.0f} us, sarcd CPU "
                  f"{row['cpu_us_per_cycle']:.0f} us/cycle, emulator {row['cpu_pct_emulator']:.0f}"
                  f" %, junk sent {row['junk'].get('sent', 0)}, faults {row['faults'] or 'none'}")
        runs.append(pair)
    quiet = sum(r["quiet"]["overrun_pct"] for r in runs) / len(runs)
    flooded = sum(r["flooded"]["overrun_pct"] for r in runs) / len(runs)
    ratio = flooded / quiet if quiet else None
    print(f"overruns quiet {quiet:.2f} %, flooded {flooded:.2f} %: x"
          f"{ratio if ratio is not None else float('nan'):.2f}")
    result = {"bus": bus.interface, "guest": guest, "rate_hz": args.rate,
              "duration_s": args.duration, "junk_rate_hz": args.junk_rate,
              "junk_load_pct": load, "floor": floor, "runs": runs,
              "overrun_pct_quiet": quiet, "overrun_pct_flooded": flooded,
              "overrun_ratio": ratio}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
