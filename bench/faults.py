"""Injected against survived: every emulator fault injection, what sarcd counted and did.

    python bench/faults.py [--rate 250] [--duration 3] [--json bench/results/faults.json]

In one process over python-can's virtual bus (bench/inprocess.py; tests/test_faults.py
asserts the same outcomes). Prints one row per injection and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from bench.inprocess import daemon, daemon_config, drive, new_channel  # noqa: E402
from drive_emulator.config import EmulatorConfig  # noqa: E402
from drive_emulator.faults import FaultConfig  # noqa: E402

CASES = {
    "drop 2%": FaultConfig(drop_fraction=0.02),
    "delay 0.5 ms": FaultConfig(delay_ms=0.5),
    "delay 6 ms": FaultConfig(delay_ms=6.0),
    "duplicate 5%": FaultConfig(duplicate_fraction=0.05),
    "reorder 2%": FaultConfig(reorder_fraction=0.02),
    "silent 10 ms": FaultConfig(silent_at_s=1.0, silent_for_s=0.01),
    "silent 500 ms": FaultConfig(silent_at_s=1.0, silent_for_s=0.5),
    "wrong length 3%": FaultConfig(wrong_length_fraction=0.03),
    "stale counter 3%": FaultConfig(stale_fraction=0.03),
    "encoder spike 1%": FaultConfig(spike_fraction=0.01),
    "velocity extreme 1%": FaultConfig(velocity_extreme_fraction=0.01),
    "stuck encoder offset": FaultConfig(spike_fraction=1.0),
    "drive EncoderError": FaultConfig(fault_at_s=1.0, fault_kind="EncoderError"),
    "drive OverCurrent": FaultConfig(fault_at_s=1.0, fault_kind="OverCurrent"),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=250.0)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--json", default=str(HERE / "results" / "faults.json"))
    args = ap.parse_args()
    out = {}
    for name, faults in CASES.items():
        ch = new_channel()
        with drive(ch, replace(EmulatorConfig(), faults=faults)) as node, \
                daemon(ch, daemon_config(args.rate)) as d:
            rc = d.run(duration=args.duration)
        s = d.summary()
        row = {"injected": dict(node.inject.injected), "rc": rc, "faults": s["faults"],
               "missed_feedback": s["missed_feedback"], "bad_frames": s["bad_frames"],
               "rms_error_last_1s": s.get("rms_error_last_1s"), "drive_state": node.state}
        out[name] = row
        outcome = f"fault {next(iter(s['faults']))}" if s["faults"] else "ride through"
        print(f"{name:22} injected {row['injected']}; sarcd: {outcome}, missed "
              f"{row['missed_feedback']}, bad {row['bad_frames']}, rc {rc}", flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
