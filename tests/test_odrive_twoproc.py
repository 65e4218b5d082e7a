"""The ODrive pair as two processes: bench/odrive_link.py's loop over sarcd.link.odrive against
an emulated ODrive process, udp_multicast in a private network namespace.

udp_multicast hands every sender its own frames back: both sides must ignore them (the drive
counts them as ``echo``), and neither may take them for data. Bounds are loose on purpose, as
this VM stalls a process for tens of ms (hence also a 2 s heartbeat timeout). The test asks for
no fault, most cycles sampled, and tracking far better than a PD loop (0.13 rad over [T/2, T])
and within 5x of the simulator's sampled run of the same length. The README's figures come from
the bench script.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sarcd.rehearsal import rig

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.netns
@pytest.mark.skipif(not rig.can_netns(), reason="needs root and unshare for a private netns")
def test_the_paper_scenario_through_an_emulated_odrive_both_sampling_modes(tmp_path):
    out = tmp_path / "odrive-link.json"
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "odrive_link.py"), "--duration",
                        "3", "--baseline-seconds", "0", "--heartbeat-timeout", "2",
                        "--json", str(out)],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    sim = res["sim_rms_error_half"]
    for mode in ("streamed", "rtr"):
        r = res["modes"][mode]
        assert r["fault"] is None, (mode, r["fault"])
        assert r["misses"] < r["cycles"] / 2, (mode, r)  # loaded VM: 27 % seen once
        assert r["rms_error_half"] < 5.0 * sim, (mode, r["rms_error_half"], sim)
        assert r["bad_frames"] == {} and r["send_errors"] == 0
        counts = r["drive"]["counts"]
        # Its own estimates came back and were ignored; the host's commands and requests
        # arrived (a datagram lost under load is allowed, hence 0.95).
        assert counts["echo"] >= 0.95 * counts["tx_Get_Encoder_Estimates"]
        assert counts["Set_Input_Torque"] >= 0.95 * r["cycles"]
    rtr = res["modes"]["rtr"]
    assert rtr["drive"]["counts"]["rtr_Get_Encoder_Estimates"] >= 0.95 * rtr["cycles"]
