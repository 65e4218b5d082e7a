"""The real daemon over the cia402 and odrive profiles, in one process on a python-can virtual
bus: sarcd's Daemon on the main thread, the emulated drive serving in a thread.

500 Hz: the two share one GIL on a loaded 2-core machine, so this proves behaviour (bring-up,
tracking, the fault path), not timing; timing is measured in bench/ and in the two-process
tests. Tracking is judged on the rows clear of stalls (tests.harness.settled_rms).
"""

from __future__ import annotations

import struct
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace

import can
import pytest

from drive_emulator.cia402 import Cia402Config, Cia402Drive, serve
from drive_emulator.odrive import ODriveConfig
from drive_emulator.odrive_state import DRV_FAULT
from sarcd.daemon import Daemon, DaemonConfig
from sarcd.frames.odrive import odrive_protocol
from sarcd.frames.states import ControllerState
from sarcd.link.cia402 import CW_ENABLE_OPERATION, CW_QUICK_STOP, SW_FAULT, Cia402LinkConfig
from sarcd.link.odrive import IDLE, ODriveLinkConfig
from sarcd.link.profiles import LinkSpec
from sarcd.rehearsal import sim
from sarcd.results.metrics import summary as record_summary
from tests.harness import (
    PROTO,
    STALL_S,
    daemon_config,
    loaded_bound,
    new_channel,
    overran_share,
    settled_rms,
    tracking_judged,
)
from tests.odrive_harness import serving

RATE, DURATION = 500.0, 4.0
NODE = {"cia402": 2, "odrive": 3}
# Link and drive agree on the ODrive's streams: estimates every cycle, heartbeats at 20 ms.
# The heartbeat watch rides through this VM's stalls of the drive's thread (over a second
# under load; the link's default is 0.5 s): no test here is about it.
ODRIVE_LINK = ODriveLinkConfig(encoder_ms=1e3 / RATE, heartbeat_ms=20.0, heartbeat_timeout=2.0)
ODRIVE = ODriveConfig(encoder_ms=1e3 / RATE, heartbeat_ms=20.0)
# Bring-up and the drive's SYNC watchdog ride through this VM's stalls (tests.harness.STALL_S).
CIA402_LINK = Cia402LinkConfig(sdo_timeout=1.0, state_timeout=2.0)
CIA402 = Cia402Config(sync_timeout_ms=STALL_S * 1e3)


def profile_config(profile: str, pipelined: bool = False) -> DaemonConfig:
    cfg = daemon_config(RATE)
    params = CIA402_LINK if profile == "cia402" else ODRIVE_LINK
    return replace(cfg, link=LinkSpec(profile, params),
                   bus=replace(cfg.bus, node_id=NODE[profile]),
                   loop=replace(cfg.loop, pipelined=pipelined))


@contextmanager
def drive_side(profile: str, channel: str, cia402: Cia402Config = CIA402
               ) -> Iterator[Callable[[], None]]:
    """The emulated drive serving ``channel``; yields what injects its fault."""
    if profile == "odrive":
        with serving(lambda: can.Bus(interface="virtual", channel=channel), [NODE[profile]],
                     ODRIVE) as axes:
            yield lambda: axes[NODE[profile]].inject_error(DRV_FAULT)
        return
    bus = can.Bus(interface="virtual", channel=channel)
    drive = Cia402Drive(bus, NODE[profile], cia402)
    stop = threading.Event()
    th = threading.Thread(target=serve, args=(bus, [drive], stop.is_set), daemon=True)
    th.start()
    try:
        yield lambda: drive.inject_fault(0x2310)  # EMCY: continuous over-current
    finally:
        stop.set()
        th.join(timeout=5)
        bus.shutdown()


def run_daemon(profile: str, channel: str, on_running: Callable[[], None] | None = None,
               pipelined: bool = False, duration: float = DURATION) -> tuple[int, Daemon]:
    bus = can.Bus(interface="virtual", channel=channel)

    def on_state(_state: int, name: str) -> None:
        if name == "Running" and on_running is not None:
            threading.Timer(1.0, on_running).start()

    try:
        d = Daemon(bus, profile_config(profile, pipelined), on_state=on_state, keep_all=True)
        return d.run(duration=duration), d
    finally:
        bus.shutdown()


def own_telemetry(tap: can.BusABC, node: int) -> dict[str, list[dict[str, float]]]:
    """Every frame of sarcd's own DBC with this node id, decoded, by message name."""
    out: dict[str, list[dict[str, float]]] = {}
    while (m := tap.recv(timeout=0)) is not None:
        try:
            name, n, values = PROTO.decode(m.arbitration_id, bytes(m.data))
        except ValueError:
            continue
        if n == node and name.startswith("Controller"):
            out.setdefault(name, []).append(values)
    return out


def sim_rms_half() -> float:
    """sarc-sim on the paper's scenario sampled at the daemon's rate, same duration."""
    scn = replace(sim.load_scenario("paper"), control_rate_hz=RATE, duration=DURATION)
    res = sim.run(scn)
    return record_summary(res["columns"], res["period"])["rms_error_half"]


# Pipelined (loop.pipelined), each cycle's RPDO or torque set-point goes out right before the
# next SYNC or estimate request: the links work unchanged in that order.
PROFILE_CYCLES = [("cia402", False), ("odrive", False), ("cia402", True), ("odrive", True)]


@pytest.mark.parametrize(("profile", "pipelined"), PROFILE_CYCLES)
def test_the_daemon_brings_the_drive_up_and_tracks_like_the_simulation(profile: str,
                                                                        pipelined: bool) -> None:
    ch = new_channel()
    tap = can.Bus(interface="virtual", channel=ch)
    with drive_side(profile, ch):
        rc, d = run_daemon(profile, ch, pipelined=pipelined)
    s = d.summary()
    telemetry = own_telemetry(tap, NODE[profile])
    tap.shutdown()
    # sarcd's own telemetry (what sarcdump --top reads) goes out in every profile, on the
    # axis's node: state, and a last-period RMS error of the tracking the summary reports.
    assert {"ControllerStatus", "ControllerTelemetry", "ControllerEffort"} <= set(telemetry)
    assert telemetry["ControllerStatus"][-1]["State"] == ControllerState.Stopped
    running = [v for v in telemetry["ControllerTelemetry"] if v["ErrorRms"] > 0]
    assert running and max(v["ErrorRms"] for v in running[-5:]) < 10 * s["rms_error_half"]
    assert rc == 0 and s["state"] == "Stopped" and s["faults"] == {}, s
    assert s["cycles"] > 0 and s["missed_feedback"] <= s["cycles"] // 2, s
    assert s["pipelined"] is pipelined
    rms, share = settled_rms(d.recorder.columns(), 1 / RATE, since=DURATION / 2)
    ref = sim_rms_half()
    # Measured here on a loaded machine: cia402 1.1x sarc-sim (its RPDO acts one SYNC late,
    # bench/cia402_delay.py), odrive 1.8x (its estimates stream on the drive's own clock, up
    # to a period old); a drive sending no feedback or the wrong
    # units is off by orders of magnitude. A run stalled so often that under a quarter of the
    # window is clear cannot judge the law: the simulated-timeline tests do.
    # Twice the bound on a loaded run (tests/harness.py LOADED).
    if tracking_judged(share, s):
        assert rms <= loaded_bound(3.0 * ref, s), (rms, ref, share, overran_share(s))
    assert s["final_estimates"]["J_hat"] == pytest.approx(2.0, rel=0.3), s["final_estimates"]


def test_the_daemon_tracks_a_cia402_drive_that_reports_in_si_units() -> None:
    """A drive at 0.001 rpm and 0.0001 degree (0x60A9, 0x60A8; maxon's and Synapticon's kind
    of setting): the link reads the units at bring-up, and the run is the one in increments."""
    ch = new_channel()
    with drive_side("cia402", ch, replace(CIA402, velocity_unit=0xFDB44700,
                                          position_unit=0xFC410000)):
        rc, d = run_daemon("cia402", ch)
    s = d.summary()
    assert rc == 0 and s["state"] == "Stopped" and s["faults"] == {}, s
    assert s["cycles"] > 0 and s["missed_feedback"] <= s["cycles"] // 2, s
    rms, share = settled_rms(d.recorder.columns(), 1 / RATE, since=DURATION / 2)
    if tracking_judged(share, s):
        assert rms <= loaded_bound(3.0 * sim_rms_half(), s), (rms, share, overran_share(s))
    assert s["final_estimates"]["J_hat"] == pytest.approx(2.0, rel=0.3), s["final_estimates"]


def cia402_commands(frames: list[can.Message], node: int) -> tuple[int, list[tuple[int, int]]]:
    """Where the drive first reported its fault (an index into the RPDO1s), and every RPDO1
    as (controlword, target torque)."""
    rpdo, first_fault = [], None
    for m in frames:
        if m.arbitration_id == 0x200 + node:
            rpdo.append(struct.unpack_from("<Hh", m.data))
        elif m.arbitration_id == 0x180 + node and first_fault is None and \
                struct.unpack_from("<H", m.data)[0] & SW_FAULT:
            first_fault = len(rpdo)
    assert first_fault is not None, "the drive never reported its fault"
    return first_fault, rpdo


def odrive_commands(frames: list[can.Message], node: int) -> tuple[int, list[tuple[int, int]]]:
    """The same for an ODrive: (1 for a torque set-point or 0 for Set_Axis_State IDLE, the
    torque) of every command, from the first heartbeat carrying the axis error."""
    proto = odrive_protocol()
    cmds, first_fault = [], None
    for m in frames:
        if proto.split(m.arbitration_id)[0] != node:  # sarcd's telemetry among them
            continue
        name, _, values = proto.decode_frame(m.arbitration_id, m.data, m.is_remote_frame)
        if values is None:
            continue
        if name == "Set_Input_Torque":
            cmds.append((CW_ENABLE_OPERATION, values["Input_Torque"]))
        elif name == "Set_Axis_State":
            cmds.append((int(values["Axis_Requested_State"]), 0.0))
        elif name == "Heartbeat" and first_fault is None and values["Axis_Error"]:
            first_fault = len(cmds)
    assert first_fault is not None, "the drive never reported its fault"
    return first_fault, cmds


@pytest.mark.parametrize(("profile", "pipelined"), PROFILE_CYCLES)
def test_a_drive_fault_stops_the_run_with_zero_torque_from_then_on(profile: str,
                                                                   pipelined: bool) -> None:
    ch = new_channel()
    spy = can.Bus(interface="virtual", channel=ch)
    try:
        with drive_side(profile, ch) as inject:
            # The fault ends the run: its duration is this test's patience for it.
            rc, d = run_daemon(profile, ch, on_running=inject, pipelined=pipelined,
                               duration=60.0)
        frames = []
        while (m := spy.recv(timeout=0)) is not None:
            frames.append(m)
    finally:
        spy.shutdown()
    s = d.summary()
    assert rc == 1 and s["state"] == "Fault" and s["fault"] == "DriveFault", s
    assert s["fault_node"] == NODE[profile]
    assert ("EMCY 0x2310" if profile == "cia402" else "DRV_FAULT") in s["fault_detail"], s
    node = NODE[profile]
    at, cmds = (cia402_commands if profile == "cia402" else odrive_commands)(frames, node)
    # Torque was commanded before the fault ...
    assert any(cw == CW_ENABLE_OPERATION and torque != 0 for cw, torque in cmds[:at])
    # ... and from the fault on (one command of a cycle that ran before the daemon read the
    # report may follow it on a stalled machine) nothing but zero torque and the stop.
    trip = next(i for i in range(at, len(cmds)) if cmds[i][1] == 0)
    assert trip - at <= 1, cmds[at:trip + 1]
    assert all(torque == 0 for _, torque in cmds[trip:]), cmds[trip:]
    # Zero first, then the stop: CiA 402 quick stop, the ODrive to IDLE.
    assert cmds[-1][0] == (CW_QUICK_STOP if profile == "cia402" else IDLE), cmds[trip:]


@pytest.mark.parametrize(("profile", "kind"), [("cia402", "NoBootUp"), ("odrive", "BringUp")])
def test_no_drive_is_a_bring_up_fault_named_in_the_summary(profile: str, kind: str) -> None:
    cfg = profile_config(profile)
    cfg = replace(cfg, loop=replace(cfg.loop, startup_timeout_s=0.5))
    bus = can.Bus(interface="virtual", channel=new_channel())
    try:
        d = Daemon(bus, cfg)
        rc = d.run(duration=1.0)
    finally:
        bus.shutdown()
    s = d.summary()
    assert rc == 1 and s["state"] == "Fault" and s["cycles"] == 0, s
    assert s["fault"] == kind and s["fault_node"] == NODE[profile], s
    assert isinstance(s["fault_detail"], str) and s["fault_detail"], s  # the link's words
