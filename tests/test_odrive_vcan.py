"""The ODrive pair over real SocketCAN (the CI's vcan guest): bench/odrive_link.py's loop and an
emulated ODrive process on vcan0, both sampling modes, with a ``candump -L`` capture decoded by
cantools and by our codec with the shipped DBC.

The guest runs Python 13-50x slower than the host (see tests/test_link_twoproc.py), so the loop
runs at SARC_VCAN_RATE (50 Hz there) on a 1 kHz plant, and the checks are behaviour: bring-up,
no fault, samples arriving, the motor tracking, every captured frame decoding. The guest stalls a
process for more than the default 0.5 s heartbeat timeout (631 ms seen once), hence 5 s here.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from sarcd import rig
from sarcd.inspect.candump import parse_line
from sarcd.odrive_protocol import DBC_PATH, odrive_protocol

ROOT = Path(__file__).resolve().parent.parent
RATE = float(os.environ.get("SARC_VCAN_RATE", "50"))


@pytest.mark.vcan
@pytest.mark.skipif(not rig.have_vcan(), reason="no SocketCAN vcan0 here (the vcan guest has)")
@pytest.mark.skipif(shutil.which("candump") is None, reason="needs can-utils")
def test_odrive_pair_over_vcan_and_its_candump_capture_decodes(tmp_path: Path) -> None:
    log = tmp_path / "candump.log"
    with log.open("w") as f:
        dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=f, stderr=subprocess.PIPE)
        try:
            time.sleep(0.5)
            p = subprocess.run([sys.executable, str(ROOT / "bench" / "odrive_link.py"), "--bus",
                                "vcan", "--rate", str(RATE), "--plant-rate", "1000",
                                "--duration", "4", "--baseline-seconds", "0",
                                "--heartbeat-timeout", "5", "--json",
                                str(tmp_path / "res.json")],
                               capture_output=True, text=True, timeout=600)
        finally:
            dump.send_signal(signal.SIGINT)
            dump.wait(timeout=10)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((tmp_path / "res.json").read_text())
    for mode in ("streamed", "rtr"):
        r = res["modes"][mode]
        assert r["fault"] is None, (mode, r)
        # The guest misses many cycles (one run, streamed: 98 of 168, with 22 overruns); the
        # check is that estimates flow and the loop tracks far better than PD (0.13 rad).
        assert r["misses"] < 0.75 * r["cycles"], (mode, r)
        assert r["rms_error_half"] < 0.05, (mode, r)
        assert r["bad_frames"] == {}
    proto = odrive_protocol()
    names: Counter[str] = Counter()
    for n, line in enumerate(log.read_text().splitlines(), 1):
        m = parse_line(line, n, str(log))
        name, node, _values = proto.decode_frame(m.arbitration_id, bytes(m.data),
                                                 m.is_remote_frame)
        assert node == 0
        names[name + ("/RTR" if m.is_remote_frame else "")] += 1
    rtr = res["modes"]["rtr"]
    assert names["Get_Encoder_Estimates/RTR"] >= rtr["cycles"]
    assert names["Set_Input_Torque"] >= sum(r["cycles"] for r in res["modes"].values())
    assert names["Heartbeat"] >= 2 and names["Set_Axis_State"] >= 4  # arm and disarm, twice
    data_lines = [ln for ln in log.read_text().splitlines() if "#R" not in ln]
    c = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                        str(DBC_PATH)], input="\n".join(data_lines[:400]) + "\n",
                       capture_output=True, text=True, timeout=120)
    assert c.returncode == 0, c.stderr
    assert "Axis_State: CLOSED_LOOP_CONTROL" in c.stdout
    assert "Get_Encoder_Estimates(Pos_Estimate: " in c.stdout
