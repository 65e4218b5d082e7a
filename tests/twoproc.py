"""Two-process scenarios, sarcd and drive-emulator as separate processes on a real bus.

    python -m tests.twoproc SCENARIO --bus vcan|netns-udp --out DIR [--rate HZ]

Prints one JSON object. With ``netns-udp`` it re-runs itself inside ``unshare -n`` and checks
the namespace holds only ``lo`` before anything is sent. The tests in test_link_twoproc.py (host,
udp_multicast) and the vcan guest (SocketCAN vcan0) call it; every wait has a timeout.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

import can

from sarcd import rig
from sarcd.bus import open_bus
from sarcd.config import BusConfig
from sarcd.protocol import Protocol


def wait_for(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise rig.RigError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.02)


def running(proc: rig.Proc) -> bool:
    return "state Running" in proc.stderr()


def converge(bus: rig.Bus, out: Path, rate: float) -> dict:
    return rig.run_pair(bus, out, 5.0, ["--rate", str(rate)])


def watchdog_on_sigkill(bus: rig.Bus, out: Path, rate: float) -> dict:
    with rig.Rig(bus, out) as r:
        emu = r.start_emulator("--json", stdout=out / "emulator.json")
        d = r.start("sarcd", ["--rate", str(rate)])
        wait_for(lambda: running(d), 15, "sarcd Running")
        time.sleep(0.5)
        d.stop(signal.SIGKILL)
        time.sleep(0.3)  # six watchdog periods
        emu.stop()
    return {"sarcd_rc": d.popen.returncode,
            "emulator": json.loads((out / "emulator.json").read_text())}


def silent_drive(bus: rig.Bus, out: Path, rate: float) -> dict:
    summary = out / "summary.json"
    with rig.Rig(bus, out) as r:
        emu = r.start_emulator("--json", stdout=out / "emulator.json")
        d = r.start("sarcd", ["--rate", str(rate), "--summary", str(summary)])
        wait_for(lambda: running(d), 15, "sarcd Running")
        time.sleep(0.5)
        emu.popen.send_signal(signal.SIGSTOP)  # the drive goes silent mid-run
        rc = d.wait(timeout=10)
        emu.popen.send_signal(signal.SIGCONT)  # it now reads what sarcd sent meanwhile
        time.sleep(0.3)
        emu.stop()
    return {"sarcd_rc": rc, "summary": json.loads(summary.read_text()),
            "emulator": json.loads((out / "emulator.json").read_text())}


def bad_frames(bus: rig.Bus, out: Path, rate: float) -> dict:
    summary = out / "summary.json"
    proto = Protocol()
    with rig.Rig(bus, out) as r:
        r.start_emulator()
        d = r.start("sarcd", ["--rate", str(rate), "--duration", "3", "--summary", str(summary)])
        wait_for(lambda: running(d), 15, "sarcd Running")
        inj = open_bus(BusConfig(interface=bus.interface, channel=bus.channel))
        try:
            fb = proto.ids["DriveFeedback"]
            for _ in range(5):
                inj.send(can.Message(arbitration_id=0x555, data=b"\xde\xad\xbe\xef",
                                     is_extended_id=False))
                inj.send(can.Message(arbitration_id=fb, data=b"\x01\x02\x03",
                                     is_extended_id=False))
                inj.send(can.Message(arbitration_id=proto.ids["DriveStatus"],
                                     data=b"\xff" * 8, is_extended_id=False))
                time.sleep(0.05)
        finally:
            inj.shutdown()
        rc = d.wait(timeout=20)
    return {"sarcd_rc": rc, "summary": json.loads(summary.read_text())}


SCENARIOS = {"converge": converge, "watchdog_on_sigkill": watchdog_on_sigkill,
             "silent_drive": silent_drive, "bad_frames": bad_frames}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", choices=sorted(SCENARIOS))
    ap.add_argument("--bus", choices=("vcan", "netns-udp"), required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--rate", type=float, default=500.0)
    args = ap.parse_args()
    if args.bus == "netns-udp" and os.environ.get(rig.INSIDE_ENV) != "1":
        cmd = rig.in_private_namespace([sys.executable, "-m", "tests.twoproc", *sys.argv[1:]])
        return os.spawnvpe(os.P_WAIT, cmd[0], cmd, {**os.environ, rig.INSIDE_ENV: "1"})
    if args.bus == "netns-udp":
        rig.prepare_private_namespace()
    bus = rig.VCAN if args.bus == "vcan" else rig.UDP
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = SCENARIOS[args.scenario](bus, out, args.rate)
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
