"""Soak: long runs that drift would ruin.

    python bench/soak.py offline [--duration 3600] [--json bench/results/soak-offline.json]
    python bench/soak.py realtime [--duration 600] [--rate 1000] [--rt-priority 50]
                                  [--sarcd-config FILE] [--json bench/results/soak-realtime.json]

offline: the sampled paper scenario, and the slow trajectory (a 0.5 rad/s cosine) with friction
hysteresis, each for an hour of simulated time. Reported: the range of every estimate, the RMS
error per minute (first settled minute, i.e. the second, against the last), and
current_rms_diff of the first and last 10%. Targets (issue 7): estimates bounded, last minute
within 1.5x of the first settled one, current_rms_diff not growing.

realtime: sarcd and drive-emulator as two processes (sarc-rig) for 10 minutes at 1 kHz, RSS of
both sampled every second. Targets: no fault, overruns <= 0.1%, RSS growth under 5 MB.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

from bench.progress import Progress  # noqa: E402
from sarcd.cli.common import write_json  # noqa: E402
from sarcd.control import trajectory  # noqa: E402
from sarcd.rehearsal import sim  # noqa: E402
from sarcd.results.metrics import current_rms_diff  # noqa: E402

ESTIMATES = ("J_hat", "Bk_hat", "tau_st_hat", "psi1_hat", "psi2_hat", "psi3_hat", "psi4_hat",
             "rho_hat")


def scenarios(duration: float) -> dict[str, sim.Scenario]:
    paper = replace(sim.load_scenario("paper"), duration=duration)
    fr = paper.plant.motor.friction
    # Slow: 0.2 cos(0.5 t) - 0.2 peaks at 0.1 rad/s, deep in the Stribeck dip (T0 = 10 s/rad).
    slow = replace(
        paper, trajectory=trajectory.TrajectorySpec(
            "cosine", replace(paper.trajectory.params, omega=0.5)),
        plant=replace(paper.plant, motor=replace(paper.plant.motor, friction=replace(
            fr, hysteresis=replace(fr.hysteresis, enabled=True)))))
    # The same with Psi^ leakage on (psi_sigma 0.01): see README "Reliability".
    g = replace(slow.sarc.safeguards, psi_sigma=0.01)
    slow_sigma = replace(slow, sarc=replace(slow.sarc, safeguards=g))
    return {"paper": paper, "slow_hysteresis": slow, "slow_hysteresis_sigma": slow_sigma}


def rms_per_minute(t: np.ndarray, x: np.ndarray) -> list[float]:
    """RMS of x over each whole minute of t."""
    return [float(np.sqrt(np.mean(x[(t >= 60 * m) & (t < 60 * (m + 1))] ** 2)))
            for m in range(int(t[-1] // 60))]


def estimate_ranges(cols: dict[str, np.ndarray], where: np.ndarray) -> dict[str, list[float]]:
    return {k: [float(np.nanmin(cols[k][where])), float(np.nanmax(cols[k][where]))]
            for k in ESTIMATES}


def soak_report(cols: dict[str, np.ndarray], period: float) -> dict:
    t, e = cols["t"], cols["q"] - cols["qd"]
    per_min = rms_per_minute(t, e)
    crd_min = rms_per_minute(t[1:], np.diff(cols["i"]))
    first_settled, last = per_min[1], per_min[-1]
    ranges = estimate_ranges(cols, np.ones_like(t, dtype=bool))
    settled = estimate_ranges(cols, t >= 60.0)
    crd = current_rms_diff(cols["i"])
    return {
        "duration_s": float(t[-1]), "rms_error_per_minute": per_min,
        "rms_first_settled_minute": first_settled, "rms_last_minute": last,
        "last_over_first_settled": last / first_settled,
        "estimate_ranges": ranges,
        "estimate_ranges_after_minute_1": settled,
        "all_finite": bool(all(np.isfinite(cols[k]).all() for k in ESTIMATES)),
        "current_rms_diff": crd,
        "current_rms_diff_ratio": crd["last_10pct"] / crd["first_10pct"],
        # The first minute holds the adaptation transient; growth is judged from the second.
        "current_rms_diff_per_minute": crd_min,
        "current_rms_diff_last_over_first_settled": crd_min[-1] / crd_min[1],
        "pass": bool(last <= 1.5 * first_settled and crd_min[-1] <= 1.5 * crd_min[1] and
                     all(np.isfinite(cols[k]).all() for k in ESTIMATES)),
    }


def offline(args: argparse.Namespace) -> dict:
    out = {}
    progress = Progress("bench/soak.py offline")
    runs = scenarios(args.duration)
    for n, (name, scn) in enumerate(runs.items()):
        progress.update(n / len(runs), f"{name} running")
        t0 = time.perf_counter()
        res = sim.run(scn)
        rep = soak_report(res["columns"], res["period"])
        rep["wall_s"] = time.perf_counter() - t0
        out[name] = rep
        print(f"{name}: {rep['duration_s']:.0f} s simulated in {rep['wall_s']:.0f} s; RMS "
              f"minute 2 {rep['rms_first_settled_minute']:.3g}, last {rep['rms_last_minute']:.3g}"
              f" (x{rep['last_over_first_settled']:.2f}); current_rms_diff first/last 10% "
              f"{rep['current_rms_diff']['first_10pct']:.3g}/"
              f"{rep['current_rms_diff']['last_10pct']:.3g}, minute 2/last "
              f"{rep['current_rms_diff_per_minute'][1]:.3g}/"
              f"{rep['current_rms_diff_per_minute'][-1]:.3g}; "
              f"{'PASS' if rep['pass'] else 'FAIL'}", flush=True)
        del res
    progress.close()
    return out


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def realtime(args: argparse.Namespace) -> dict:
    outdir = HERE / "results" / "soak-realtime"
    cmd = [sys.executable, "-m", "sarcd.cli.rig", "--duration", str(args.duration), "--rate",
           str(args.rate), "--out", str(outdir), "--json", "--no-plot", "--no-record"]
    if args.rt_priority:
        cmd += ["--rt-priority", str(args.rt_priority)]
    if args.sarcd_config:
        cmd += ["--sarcd-config", args.sarcd_config]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    samples: dict[str, list[tuple[float, int]]] = {"sarcd": [], "drive-emulator": []}
    done = threading.Event()

    progress = Progress("bench/soak.py realtime")

    def sample() -> None:
        t0 = time.monotonic()
        while not done.wait(1.0):
            rss = samples["sarcd"][-1][1] / 1024 if samples["sarcd"] else float("nan")
            progress.update(min(1.0, (time.monotonic() - t0) / args.duration),
                            f"sarcd RSS {rss:.1f} MB")
            for name in samples:
                pattern = "sarcd.cli.daemon" if name == "sarcd" else "drive_emulator.cli"
                pids = subprocess.run(["pgrep", "-f", pattern], capture_output=True,
                                      text=True).stdout.split()
                for pid in pids[:1]:
                    kb = rss_kb(int(pid))
                    if kb:
                        samples[name].append((time.monotonic() - t0, kb))

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    stdout, _ = proc.communicate(timeout=args.duration + 300)
    done.set()
    th.join(timeout=5)
    progress.close()
    result = json.loads(stdout)
    s = result["summary"]
    rss = {}
    for name, pts in samples.items():
        if len(pts) > 20:
            kb = np.array([p[1] for p in pts])
            # sarcd's bounded history (keep_seconds, 120 s) fills first: growth is measured
            # from 130 s on, when memory must be flat.
            settled = kb[130:] if len(kb) > 200 else kb[10:]
            rss[name] = {"first_kb": int(settled[0]), "last_kb": int(settled[-1]),
                         "max_kb": int(settled.max()),
                         "growth_mb": float(settled[-1] - settled[0]) / 1024}
    out = {"duration_s": args.duration, "rate_hz": args.rate, "cycles": s["cycles"],
           "sarcd_config": args.sarcd_config, "sarcd_rc": result["sarcd_rc"],
           "overruns": s["overruns"], "overrun_pct": 100.0 * s["overruns"] / max(1, s["cycles"]),
           "missed_feedback": s["missed_feedback"], "faults": s["faults"],
           "latency_us": s["latency_us"], "period_jitter_us": s["period_jitter_us"],
           "rms_error_half": s.get("rms_error_half"), "rss": rss}
    out["pass"] = bool(not s["faults"] and out["overrun_pct"] <= 0.1 and
                       all(r["growth_mb"] < 5.0 for r in rss.values()) and len(rss) == 2)
    write_json("-", out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", choices=("offline", "realtime"))
    ap.add_argument("--duration", type=float)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--rt-priority", type=int, default=50)
    ap.add_argument("--sarcd-config", help="realtime: sarcd.yaml for the daemon")
    ap.add_argument("--json")
    args = ap.parse_args()
    args.duration = args.duration or (3600.0 if args.mode == "offline" else 600.0)
    result = offline(args) if args.mode == "offline" else realtime(args)
    path = Path(args.json or HERE / "results" / f"soak-{args.mode}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(str(path), result)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
