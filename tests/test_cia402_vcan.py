"""The cia402 pair over real SocketCAN (the vcan guest): candump sees the CANopen traffic on its
standard COB-IDs, in the layouts of dbc/cia402.dbc.

Until the daemon is wired to the link, the pair is bench/cia402_pair.py (SARC on the link's
seam, the emulated drive in a second process). The guest runs Python 13-50x slower than the
host (tests/test_link_twoproc.py), hence 50 Hz, a 1 kHz plant and generous waits.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cantools
import pytest

from sarcd import rig
from sarcd.inspect.candump import parse_line

ROOT = Path(__file__).resolve().parent.parent
DBC = cantools.database.load_file(str(ROOT / "dbc" / "cia402.dbc"))


@pytest.mark.vcan
@pytest.mark.skipif(not rig.have_vcan(), reason="no SocketCAN vcan0 here; runs in the vcan guest")
@pytest.mark.skipif(shutil.which("candump") is None, reason="needs can-utils")
def test_cia402_pair_on_vcan0_shows_sync_and_pdos_on_their_cob_ids(tmp_path: Path) -> None:
    log = tmp_path / "candump.log"
    with log.open("w") as out:
        dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=out)
        try:
            time.sleep(0.5)
            pair = subprocess.run(
                [sys.executable, "-m", "bench.cia402_pair", "--interface", "socketcan",
                 "--channel", "vcan0", "--rate", "50", "--duration", "4", "--plant-rate", "1000",
                 "--sync-timeout-ms", "1000", "--arm-timeout", "60", "--sdo-timeout", "2",
                 "--json", str(tmp_path / "pair.json")],
                cwd=ROOT, capture_output=True, text=True, timeout=300)
        finally:
            dump.send_signal(signal.SIGINT)
            dump.wait(10)
    assert pair.returncode == 0, pair.stdout + pair.stderr
    result = json.loads((tmp_path / "pair.json").read_text())
    assert result["fault"] is None and result["cycles"] > 0
    frames = [parse_line(line) for line in log.read_text().splitlines() if line.strip()]
    seen: dict[int, set[int]] = {}
    for f in frames:
        seen.setdefault(f.arbitration_id, set()).add(len(f.data))
    # SYNC, TPDO1, TPDO2, RPDO1, heartbeats, SDO, NMT on the predefined connection set.
    expected = {0x080: {0}, 0x181: {6}, 0x281: {6}, 0x201: {4}, 0x701: {1}, 0x77F: {1},
                0x601: {8}, 0x581: {8}, 0x000: {2}}
    for cob, lengths in expected.items():
        assert seen.get(cob) == lengths, (hex(cob), seen.get(cob))
    syncs = sum(f.arbitration_id == 0x080 for f in frames)
    tpdo1 = [DBC.decode_message(0x181, bytes(f.data)) for f in frames if f.arbitration_id == 0x181]
    assert syncs >= result["cycles"] - result["skipped_slots"] - 1  # one per cycle it ran
    assert any(d["Statusword"] & 0x6F == 0x27 for d in tpdo1)  # operation enabled
