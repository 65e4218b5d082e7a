"""sarcd over the odrive profile on real SocketCAN (the CI's vcan guest): the daemon and an
emulated ODrive as two processes on vcan0, both sampling modes, each run captured by
``candump -L`` and decoded by cantools and by our codec with the shipped DBC.

The guest runs Python 13-50x slower than the host (see tests/test_link_twoproc.py), so sarcd
runs at SARC_VCAN_RATE (50 Hz there) on a 1 kHz plant, and the checks are behaviour: bring-up,
no fault, samples arriving, the motor tracking, every captured frame decoding. The guest stalls
a process for more than the default 0.5 s heartbeat timeout (631 ms seen once), hence ten times
that there (tests/twoproc.py converge_profile).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from sarcd.cli import dump
from sarcd.frames.odrive import DBC_PATH, odrive_protocol
from sarcd.inspect.candump import parse_line
from sarcd.rehearsal import rig
from sarcd.results.record import read_csv
from tests.harness import overran_share, ran_clean, run_report, settled_rms, tracking_judged
from tests.test_link_twoproc import VCAN_RATE, scenario


@pytest.mark.vcan
@pytest.mark.skipif(not rig.have_vcan(), reason="no SocketCAN vcan0 here (the vcan guest has)")
@pytest.mark.skipif(shutil.which("candump") is None, reason="needs can-utils")
@pytest.mark.parametrize("sampling", ["streamed", "rtr"])
def test_sarcd_over_odrive_on_vcan_and_its_candump_capture_decodes(
        sampling: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    r = scenario("converge_odrive" + ("_rtr" if sampling == "rtr" else ""), "vcan", tmp_path)
    s = r["summary"]
    assert ran_clean(r), run_report(r)
    # The guest misses many cycles (a bench run, streamed: 98 of 168); the check is that
    # estimates flow and the loop closes through the profile, far better than PD (0.13 rad).
    # Tracking is judged on the host, and here only on a run that kept most of its slots
    # (tests/test_link_twoproc.py OVERLOADED): with a CPU hog beside the guest, RTR
    # tracked at 1.3e-2 in one run, and at 5.8e-2 in another that overran 35 % of its slots.
    assert s["missed_feedback"] < 0.75 * s["cycles"], s
    rms, share = settled_rms(read_csv(r["record"]), 1 / VCAN_RATE, since=4.0)
    if tracking_judged(share, s):
        assert rms < 0.05, (rms, overran_share(s))
    proto = odrive_protocol()
    names: Counter[str] = Counter()
    log = Path(r["candump_log"])
    for n, line in enumerate(log.read_text().splitlines(), 1):
        m = parse_line(line, n, str(log))
        if m.arbitration_id >= 0x700:  # sarcd's own telemetry (dbc/sarcd.dbc)
            continue
        name, node, _values = proto.decode_frame(m.arbitration_id, bytes(m.data),
                                                 m.is_remote_frame)
        assert node == 1
        names[name + ("/RTR" if m.is_remote_frame else "")] += 1
    if sampling == "rtr":
        assert names["Get_Encoder_Estimates/RTR"] >= s["cycles"]
    else:
        assert names["Get_Encoder_Estimates/RTR"] == 0
        assert names["Get_Encoder_Estimates"] >= s["cycles"] - s["missed_feedback"]
    assert names["Set_Input_Torque"] >= s["cycles"]
    assert names["Heartbeat"] >= 2 and names["Set_Axis_State"] >= 2  # arm and disarm
    # The shipped DBC lists node 0's IDs (node N's are ID + N << 5, as in ODrive's own):
    # cantools reads node 1's data frames moved to node 0.
    data_lines = []
    for ln in log.read_text().splitlines():
        stamp, iface, frame = ln.split()
        cob, data = frame.split("#", 1)
        if not data.startswith("R") and int(cob, 16) < 0x700:
            data_lines.append(f"{stamp} {iface} {int(cob, 16) & 0x1F:03X}#{data}")
    c = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                        str(DBC_PATH)], input="\n".join(data_lines) + "\n",
                       capture_output=True, text=True, timeout=120)
    assert c.returncode == 0, c.stderr
    decoded = c.stdout.splitlines()
    assert "Axis_State: CLOSED_LOOP_CONTROL" in c.stdout
    assert "Get_Encoder_Estimates(Pos_Estimate: " in c.stdout
    # The stop: torque 0, then IDLE.
    torques = [ln for ln in decoded if "Set_Input_Torque(" in ln]
    assert "Input_Torque: 0.0" in torques[-1], torques[-1]
    states = [ln for ln in decoded if "Set_Axis_State(" in ln]
    assert "Axis_Requested_State: IDLE" in states[-1], states[-1]
    # sarcdump reads the whole capture in ODrive's ID scheme: requests, sarcd's telemetry.
    assert dump.main([str(log), "--profile", "odrive", "--json", "--quiet", "--stats"]) == 0
    report = json.loads(capsys.readouterr().out)["stats"]
    lines = [ln for ln in log.read_text().splitlines() if ln.strip()]
    assert report["frames"] == len(lines) and report["errors"] == {}, report["errors"]
    assert report["messages"]["Set_Input_Torque[1]"]["count"] == names["Set_Input_Torque"]
    assert report["messages"]["ControllerTelemetry[1]"]["count"] > 0
