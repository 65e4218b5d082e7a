"""sarcd and drive-emulator as two processes: over udp_multicast in a private network
namespace on the host (root), and over SocketCAN vcan0 where the kernel has it (the CI guest).

The loop runs at 500 Hz: two Python processes on two cores with other load beside them; the
benchmark (bench/link.py) measures what rate this machine holds. In the vcan guest (software
emulation) Python runs 13-50x slower than on the host: the law step takes 0.5 ms instead of
10 us, feedback-to-command latency is ~2 ms, and at 200 Hz or 100 Hz a fifth of the cycles
overran, and starting any process (cansend, candump) stalls both for tens of milliseconds.
tests/vcan/inside.sh therefore runs at SARC_VCAN_RATE=50 (no overrun in 250 cycles) with
tests/vcan/sarcd-guest.yaml (25 missed feedbacks, 0.5 s, before FeedbackLost) and
emulator-guest.yaml (plant at 1 kHz, which the guest can integrate in real time; a 200 ms
command watchdog). sarc-sim with that set-up gives 9e-4 rad RMS over the last second of 5 s;
the guest's 2 ms latency, a tenth of the period, adds a delay the simulator does not have: the
bound is 4e-3 below 200 Hz (measured in the guest: 1.5e-3), 2e-3 at the host's 500 Hz
(sarc-sim: 2.4e-4). On the host, sarcd allows 125 missed feedbacks and the drive a 250 ms
watchdog (tests/fixtures/*-netns.yaml), for the same reason as the in-process harness: this VM
stalls processes for tens of ms, and longer with a CPU-bound process beside the suite.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sarcd.rehearsal import rig
from sarcd.results.record import read_csv
from tests.harness import (
    LOADED,
    OVERLOADED,
    loaded_bound,
    overran_share,
    ran_clean,
    run_report,
    settled_rms,
    tracking_judged,
)

ROOT = Path(__file__).resolve().parent.parent
VCAN_RATE = float(os.environ.get("SARC_VCAN_RATE", "500"))
VCAN_CONFIGS = [arg for env, flag in (("SARC_VCAN_SARCD_CONFIG", "--sarcd-config"),
                                       ("SARC_VCAN_EMULATOR_CONFIG", "--emulator-config"))
                for arg in ((flag, os.environ[env]) if os.environ.get(env) else ())]
NEED_VCAN = pytest.mark.skipif(not rig.have_vcan(), reason="no SocketCAN vcan0 here (the kernel "
                               "has no CAN); runs in the vcan guest, see tests/vcan/")

BUSES = [
    pytest.param("netns-udp", marks=[pytest.mark.netns, pytest.mark.skipif(
        not rig.can_netns(), reason="needs root and unshare for a private network namespace")]),
    pytest.param("vcan", marks=[pytest.mark.vcan, NEED_VCAN]),
]


NETNS_CONFIG = ["--sarcd-config", str(ROOT / "tests" / "fixtures" / "sarcd-netns.yaml"),
                "--emulator-config", str(ROOT / "tests" / "fixtures" / "emulator-netns.yaml")]


def scenario(name: str, bus: str, tmp_path: Path) -> dict:
    rate = VCAN_RATE if bus == "vcan" else 500.0
    extra = VCAN_CONFIGS if bus == "vcan" else NETNS_CONFIG
    proc = subprocess.run([sys.executable, "-m", "tests.twoproc", name, "--bus", bus, "--out",
                           str(tmp_path), "--rate", str(rate), *extra], capture_output=True,
                          text=True,
                          timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.netns
@pytest.mark.skipif(not rig.can_netns(), reason="needs root and unshare for a private network "
                    "namespace")
@pytest.mark.parametrize("profile", ["cia402", "odrive"])
def test_closed_loop_converges_over_the_profile(profile: str, tmp_path: Path) -> None:
    r = scenario(f"converge_{profile}", "netns-udp", tmp_path)
    s = r["summary"]
    assert ran_clean(r), run_report(r)
    # The converge test's bound, on the same rows (sarc-sim: 2.4e-4 at 500 Hz; measured here
    # on the settled rows of [4, 5] s: cia402 2.3e-4, odrive 9.3e-4, its estimates streamed on
    # the drive's clock up to a period old).
    rms, share = settled_rms(read_csv(r["record"]), 1 / 500.0, since=4.0)
    if share >= 0.25:
        assert rms < 2e-3, rms
    assert s["final_estimates"]["J_hat"] == pytest.approx(2.0, rel=0.2)
    # The drive-emulator served the profile on node 1 and heard sarcd's commands.
    node = r["emulator"]["nodes"]["1"]
    assert r["emulator"]["profile"] == profile
    sent = node["frames"].get("rpdo" if profile == "cia402" else "Set_Input_Torque", 0)
    assert sent >= s["cycles"] // 2, node["frames"]


@pytest.mark.parametrize("bus", BUSES)
def test_closed_loop_converges(bus: str, tmp_path: Path) -> None:
    r = scenario("converge", bus, tmp_path)
    rate = VCAN_RATE if bus == "vcan" else 500.0
    s = r["summary"]
    assert r["sarcd_rc"] == 0 and s["faults"] == {}, run_report(r)
    # Judged on the rows of [4, 5] s clear of any stall (see tests/harness.settled_rms), when
    # a busy machine left enough of them; test_daemon_simtime.py judges the same code always.
    rms, share = settled_rms(read_csv(r["record"]), 1 / rate, since=4.0)
    # In the guest (below 200 Hz) the bounds follow the share of the run's slots that overran
    # (LOADED above): with a CPU hog beside the guest, 32 of 247 slots overran and the
    # settled rows tracked at 4.9e-3 (1.5e-3 without the hog).
    overran = overran_share(s)
    host = rate >= 200
    bound = 2e-3 if host else 4e-3 if overran < LOADED else 1e-2
    if tracking_judged(share, s, host):
        assert rms < bound, (rms, overran)  # see the module doc
    # In the guest (50 Hz) the 2 ms feedback-to-command latency, a tenth of the period, acts
    # like extra inertia and only ever raised J^ (true 2.0, initial 1.0): 2.2-2.7 over quiet
    # guest runs' last seconds, 2.90 with 7.6 % of the slots overrun beside a CPU hog, against
    # sarc-sim's 2.10 at 50 Hz without the delay. The lower bound holds in every case: an
    # estimate that never left its initial 1.0 fails.
    j_hat = s["final_estimates"]["J_hat"]
    if host:
        assert j_hat == pytest.approx(2.0, rel=0.2)
    else:
        assert j_hat >= 1.4, (j_hat, overran)
        if overran < OVERLOADED:
            assert j_hat <= (2.8 if overran < LOADED else 3.2), (j_hat, overran)
    # The drive heard every Sync of the cycles sarcd ran (and those before it was Running).
    assert r["emulator"]["frames"]["sync"] >= s["cycles"]


@pytest.mark.parametrize("bus", BUSES)
def test_the_pipelined_loop_converges(bus: str, tmp_path: Path) -> None:
    r = scenario("converge_pipelined", bus, tmp_path)
    rate = VCAN_RATE if bus == "vcan" else 500.0
    s = r["summary"]
    assert r["sarcd_rc"] == 0 and s["faults"] == {}, run_report(r)
    assert s["pipelined"] is True
    rms, share = settled_rms(read_csv(r["record"]), 1 / rate, since=4.0)
    host = rate >= 200
    if tracking_judged(share, s, host):
        # On the host the converge test's bound (one sample of delay costs nothing measurable
        # at 500 Hz: sarc-sim 0.98x with it). In the guest at 50 Hz the sample is a 20 ms
        # period older, and the guest's wake-ups move its age (p99 34.6 ms in a CI run): there
        # the settled rows tracked at 4.75e-3 with 2 % of the slots overrun (5.0e-4 on
        # simulated time at 50 Hz), so the guest holds it to the loaded bound: convergence,
        # not precision, which the guest cannot time.
        bound = 2e-3 if host else 1e-2
        assert rms < bound, (rms, overran_share(s))
    assert s["final_estimates"]["J_hat"] >= 1.4
    # The order of the frames and the age of each sample are pinned on simulated time
    # (tests/test_pipelined.py); here, that ages were taken from the answers that came.
    assert 0 < s["sample_age_us"]["count"] <= s["cycles"]
    assert r["emulator"]["frames"]["sync"] >= s["cycles"]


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
    assert r["sarcd_rc"] == 0 and s["faults"] == {}, run_report(r)
    # The receive filters keep the unknown ID out (the kernel's on SocketCAN, python-can's
    # on udp_multicast): it never reaches sarcd, so it is not counted.
    assert "unknown_id" not in s["bad_frames"]
    assert s["bad_frames"]["wrong_length"] == 5
    assert s["bad_frames"]["out_of_range"] == 5


def sim_rms_half(node: int, rate: float, bus: str, n_axes: int) -> float:
    """Axis ``node``'s own sarc-sim sampled run: its reference, its motor, the run's rate."""
    from dataclasses import replace

    from sarcd.control import trajectory
    from sarcd.rehearsal import sim
    from sarcd.results.metrics import summary as record_summary
    from sarcd.schema import build
    from tests.twoproc import AXES, AXES_DURATION, plant_rate

    scn = sim.load_scenario("paper")
    traj, motor = AXES[node]
    plant = scn.plant
    if bus == "vcan" and os.environ.get("SARC_VCAN_EMULATOR_CONFIG"):  # the guest's plant rate
        plant = replace(plant, rate_hz=1000.0)
    plant = replace(plant, rate_hz=plant_rate(n_axes, plant.rate_hz))
    plant = replace(plant, motor=build(type(plant.motor), {**{"J": plant.motor.J,
                                                             "B": plant.motor.B}, **motor}))
    scn = replace(scn, trajectory=trajectory.parse(traj), plant=plant, control_rate_hz=rate,
                  duration=AXES_DURATION)
    res = sim.run(scn)
    return record_summary(res["columns"], res["period"])["rms_error_half"]


@pytest.mark.parametrize(("bus", "n"), [
    *[pytest.param(b.values[0], 2, marks=b.marks) for b in BUSES],
    pytest.param("netns-udp", 4, marks=BUSES[0].marks)])
def test_axes_on_one_bus_each_track_like_their_own_simulation(bus: str, n: int,
                                                              tmp_path: Path) -> None:
    """Two axes on either bus; four at 500 Hz on the host (the guest's emulator cannot
    integrate four plants in real time)."""
    r = scenario({2: "two_axes", 4: "four_axes"}[n], bus, tmp_path)
    rate = VCAN_RATE if bus == "vcan" else 500.0
    s = r["summary"]
    assert r["sarcd_rc"] == 0 and s["faults"] == {}, run_report(r)
    nodes = [str(k) for k in range(1, n + 1)]
    overran = overran_share(s)
    # One Sync per cycle served every drive: each answered every one it saw.
    syncs = {r["emulator"]["nodes"][k]["frames"]["sync"] for k in nodes}
    assert len(syncs) == 1 and syncs.pop() >= s["cycles"]
    for node in nodes:
        cols = read_csv(tmp_path / f"record-node{node}.csv")
        # Judged on the rows of [T/2, T] clear of any stall (tests/harness.settled_rms), when
        # a busy machine left enough of them (the simulated-timeline tests judge always).
        got, share = settled_rms(cols, 1 / rate, since=cols["t"][-1] / 2)
        ref = sim_rms_half(int(node), rate, bus, n)
        # On the host 1.5x of the axis's own simulation, 3x on a loaded run
        # (tests/harness.loaded_bound; an offline replay of such a run's own skipped slots
        # tracks at 1.0-1.1x: what costs is the late wake-ups, p99 2.5 ms of a 2 ms period,
        # which the simulator does not have).
        # In the guest the 2 ms latency at 50 Hz adds a delay the simulator lacks (module doc),
        # and one emulator integrating two 1 kHz plants under TCG lags real time: with a CPU
        # hog on the host, 82 of 166 cycles overran and axis 1 tracked at 4.7e-3 rad on its
        # settled rows. There the test asks for convergence, not its figure: under 1e-2, where
        # PD is at 0.13 and an axis on another axis's reference or motor is 0.1 rad off.
        bound = loaded_bound(1.5 * ref, s) if bus == "netns-udp" else 1e-2
        if tracking_judged(share, s):
            assert got <= bound, (node, got, ref, share, overran)


@pytest.mark.vcan
@NEED_VCAN
@pytest.mark.skipif(shutil.which("candump") is None, reason="needs can-utils")
def test_candump_capture_is_decoded_and_replayed(tmp_path: Path) -> None:
    from sarcd.inspect.candump import format_line, parse_line, read_log

    r = scenario("candump_capture", "vcan", tmp_path)
    assert r["sarcd_rc"] == 0 and r["dump_rc"] == 0, r["dump_stderr"]
    lines = Path(r["candump_log"]).read_text().splitlines()
    assert len(lines) >= 3 * r["summary"]["cycles"]  # Sync, feedback, command a cycle
    for ln in lines:  # sarcdump writes candump's own lines, byte for byte
        assert format_line(parse_line(ln)) == ln
    st = r["stats"]
    assert st["errors"] == {}  # every frame of the session is in the DBC
    s = r["summary"]
    assert st["messages"]["Sync[0]"]["count"] >= s["cycles"]
    assert st["messages"]["CurrentCommand[1]"]["count"] >= s["cycles"]
    assert st["messages"]["DriveFeedback[1]"]["count"] >= s["cycles"] - s["missed_feedback"]
    # The rate sarcdump measures is the rate sarcd ran at. Under TCG that falls below
    # VCAN_RATE whenever the guest overruns (one CI run: 28 of 74 cycles, 37 Hz), so the check
    # is against the daemon's own count, not the nominal rate.
    assert st["messages"]["Sync[0]"]["rate_hz"] == pytest.approx(
        (s["cycles"] - 1) / s["duration_s"], rel=0.1)
    assert st["messages"]["Sync[0]"]["rate_hz"] <= VCAN_RATE * 1.05
    # canplayer accepted sarcdump's --log and put the same frames back on vcan0.
    assert r["canplayer_rc"] == 0, r["canplayer_stderr"]
    sent = [(m.arbitration_id, bytes(m.data)) for m in read_log(r["sarcdump_log"])]
    seen = [(m.arbitration_id, bytes(m.data)) for m in read_log(r["replayed_log"])]
    assert seen == sent
    keep = os.environ.get("SARC_VCAN_FIXTURES")
    if keep:  # the guest hands real candump lines back as fixtures for tests/test_dump.py
        Path(keep).mkdir(parents=True, exist_ok=True)
        (Path(keep) / "candump-vcan.log").write_text("\n".join(lines[:60]) + "\n")
