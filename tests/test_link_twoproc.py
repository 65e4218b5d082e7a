"""sarcd and drive-emulator as two processes: over udp_multicast in a private network
namespace on the host (root), and over SocketCAN vcan0 where the kernel has it (the CI guest).

The loop runs at 500 Hz: two Python processes on two cores with other load beside them; the
benchmark (bench/link.py) measures what rate this machine holds.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sarcd import rig

ROOT = Path(__file__).resolve().parent.parent

BUSES = [
    pytest.param("netns-udp", marks=[pytest.mark.netns, pytest.mark.skipif(
        not rig.can_netns(), reason="needs root and unshare for a private network namespace")]),
    pytest.param("vcan", marks=[pytest.mark.vcan, pytest.mark.skipif(
        not rig.have_vcan(), reason="no SocketCAN vcan0 here (the kernel has no CAN); "
                                    "runs in the vcan guest, see tests/vcan/")]),
]


def scenario(name: str, bus: str, tmp_path: Path, rate: float = 500.0) -> dict:
    proc = subprocess.run([sys.executable, "-m", "tests.twoproc", name, "--bus", bus, "--out",
                           str(tmp_path), "--rate", str(rate)], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("bus", BUSES)
def test_closed_loop_converges(bus: str, tmp_path: Path) -> None:
    r = scenario("converge", bus, tmp_path)
    s = r["summary"]
    assert r["sarcd_rc"] == 0 and s["faults"] == {}
    assert s["rms_error_last_1s"] < 2e-3  # sarc-sim sampled: 2.4e-4
    assert s["final_estimates"]["J"] == pytest.approx(2.0, rel=0.2)
    assert r["emulator"]["frames"]["sync"] >= 2000


@pytest.mark.parametrize("bus", BUSES)
def test_drive_watchdog_fires_when_sarcd_is_killed(bus: str, tmp_path: Path) -> None:
    r = scenario("watchdog_on_sigkill", bus, tmp_path)
    assert r["sarcd_rc"] == -9
    assert r["emulator"]["faults"] == {"CommandTimeout": 1}
    assert r["emulator"]["state"] == 2  # latched in Fault: nobody disabled and re-enabled it


@pytest.mark.parametrize("bus", BUSES)
def test_silent_drive_trips_feedback_lost(bus: str, tmp_path: Path) -> None:
    r = scenario("silent_drive", bus, tmp_path)
    s = r["summary"]
    assert r["sarcd_rc"] == 1 and s["faults"] == {"FeedbackLost": 1}
    assert s["state"] == "Fault"
    # Resumed, the drive reads sarcd's last frame: Enable 0, so it ends disabled, not enabled.
    assert r["emulator"]["state"] == 0


@pytest.mark.parametrize("bus", BUSES)
def test_injected_bad_frames_are_counted(bus: str, tmp_path: Path) -> None:
    r = scenario("bad_frames", bus, tmp_path)
    s = r["summary"]
    assert r["sarcd_rc"] == 0 and s["faults"] == {}
    assert s["bad_frames"]["unknown_id"] == 5
    assert s["bad_frames"]["wrong_length"] == 5
    assert s["bad_frames"]["out_of_range"] == 5
