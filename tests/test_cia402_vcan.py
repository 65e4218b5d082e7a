"""sarcd over the cia402 profile on real SocketCAN (the vcan guest): the daemon and an emulated
CiA 402 drive as two processes, captured by can-utils' candump; the CANopen traffic is on its
standard COB-IDs, in the layouts of dbc/cia402.dbc.

The guest runs Python 13-50x slower than the host (tests/test_link_twoproc.py), hence
SARC_VCAN_RATE (50 Hz there), a 1 kHz plant, and heartbeat and SYNC watches with ten times the
host's slack (tests/twoproc.py converge_profile). At 50 Hz the synchronous RPDO's one-cycle
delay is 20 ms: bench/cia402_delay.py gives 6.1e-4 rad RMS over [T/2, T] with it (3.3e-4
without), on a loop that never overruns; the guest's does (see the bound below).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cantools
import pytest

from sarcd.cli import dump
from sarcd.inspect.candump import parse_line
from sarcd.rehearsal import rig
from sarcd.results.record import read_csv
from tests.harness import overran_share, ran_clean, run_report, settled_rms, tracking_judged
from tests.test_link_twoproc import VCAN_RATE, scenario

ROOT = Path(__file__).resolve().parent.parent
DBC = cantools.database.load_file(str(ROOT / "dbc" / "cia402.dbc"))


@pytest.mark.vcan
@pytest.mark.skipif(not rig.have_vcan(), reason="no SocketCAN vcan0 here; runs in the vcan guest")
@pytest.mark.skipif(shutil.which("candump") is None, reason="needs can-utils")
def test_sarcd_over_cia402_on_vcan0_shows_sync_and_pdos_on_their_cob_ids(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    r = scenario("converge_cia402", "vcan", tmp_path)
    s = r["summary"]
    assert ran_clean(r), run_report(r)
    # The loop closes through the profile: far better than PD alone (0.13 rad). Tracking is
    # judged on the host (tests/test_link_twoproc.py, 2e-3 at 500 Hz); here each overrun adds
    # a period to the RPDO's 20 ms delay, and with a CPU hog beside the guest 52 of 199 cycles
    # overran and 53 samples came late: 2.1e-2 rad on the settled rows (one CI run). As for
    # the ODrive profile, a run that overran OVERLOADED of its slots is not judged.
    rms, share = settled_rms(read_csv(r["record"]), 1 / VCAN_RATE, since=4.0)
    if tracking_judged(share, s):
        assert rms < 0.05, (rms, overran_share(s))
    frames = [parse_line(line) for line in Path(r["candump_log"]).read_text().splitlines()
              if line.strip()]
    seen: dict[int, set[int]] = {}
    for f in frames:
        seen.setdefault(f.arbitration_id, set()).add(len(f.data))
    # SYNC, TPDO1, TPDO2, RPDO1, the drive's and sarcd's heartbeats, SDO, NMT: the predefined
    # connection set of node 1 and master 127.
    expected = {0x080: {0}, 0x181: {6}, 0x281: {6}, 0x201: {4}, 0x701: {1}, 0x77F: {1},
                0x601: {8}, 0x581: {8}, 0x000: {2}}
    for cob, lengths in expected.items():
        assert seen.get(cob) == lengths, (hex(cob), seen.get(cob))
    syncs = sum(f.arbitration_id == 0x080 for f in frames)
    assert syncs >= s["cycles"]  # one per cycle sarcd ran
    tpdo1 = [DBC.decode_message(0x181, bytes(f.data)) for f in frames if f.arbitration_id == 0x181]
    rpdo1 = [DBC.decode_message(0x201, bytes(f.data)) for f in frames if f.arbitration_id == 0x201]
    assert any(d["Statusword"] & 0x6F == 0x27 for d in tpdo1)  # Operation enabled
    assert any(d["TargetTorque"] != 0 for d in rpdo1)  # the law moved the motor
    # The stop: zero torque, then quick stop (controlword 0x0002), then NMT pre-operational.
    assert rpdo1[-1]["TargetTorque"] == 0 and rpdo1[-1]["Controlword"] == 0x0002
    assert rpdo1[-2]["TargetTorque"] == 0
    nmt = [bytes(f.data) for f in frames if f.arbitration_id == 0x000]
    assert nmt[-1] == bytes([0x80, 1])
    # sarcdump reads can-utils' capture whole in CANopen's ID scheme, sarcd's telemetry too.
    assert dump.main([r["candump_log"], "--profile", "cia402", "--json", "--quiet",
                      "--stats"]) == 0
    report = json.loads(capsys.readouterr().out)["stats"]
    assert report["frames"] == len(frames) and report["errors"] == {}, report["errors"]
    assert report["messages"]["SYNC[None]"]["count"] == syncs
    assert report["messages"]["ControllerStatus[1]"]["count"] > 0
