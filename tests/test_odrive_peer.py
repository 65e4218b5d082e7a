"""The emulated ODrive against a host that is not ours: the published ``odrive-can`` client
(ROX Automation, PyPI) and ODrive's own DBC that it ships, read with cantools."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import can
import pytest

from tests.harness import new_channel
from tests.odrive_harness import odrive_config, odrives

odrive_can = pytest.importorskip("odrive_can", reason="odrive-can needs Python >= 3.11")
from odrive_can.odrive import DriveError  # noqa: E402
from odrive_can.utils import get_dbc  # noqa: E402

THEIR_DBC = get_dbc()  # odrive-cansimple-0.6.10.dbc, as published by ODrive


@asynccontextmanager
async def client(channel: str) -> AsyncIterator[odrive_can.ODriveCAN]:
    """The published client on axis 0, started; stopped and its bus closed after."""
    bus = can.Bus(interface="virtual", channel=channel)
    drv = odrive_can.ODriveCAN(axis_id=0, can_bus=bus)
    await drv.start()
    try:
        yield drv
    finally:
        drv.stop()
        bus.shutdown()


async def _arm_drive_and_starve(channel: str) -> dict[str, object]:
    out: dict[str, object] = {}
    async with client(channel) as drv:
        drv.check_errors()
        drv.clear_errors()
        drv.set_controller_mode("TORQUE_CONTROL", "PASSTHROUGH")
        await drv.set_axis_state("CLOSED_LOOP_CONTROL")
        out["armed_state"] = str(drv.axis_state)
        start = await drv.get_encoder_estimates()
        states = set()
        for _ in range(40):  # 0.4 s of 0.5 Nm, commanded every 10 ms
            drv.set_input_torque(0.5)
            await asyncio.sleep(0.01)
            states.add(str(drv.axis_state))
        end = await drv.get_encoder_estimates()
        out.update(start=start, end=end, states_while_commanding=states)
        # Commands stop; the watchdog (0.3 s) must disarm the axis.
        t0 = time.monotonic()
        while str(drv.axis_state) != "IDLE" and time.monotonic() - t0 < 3.0:
            await asyncio.sleep(0.02)
        out["state_after"] = str(drv.axis_state)
        out["starved_s"] = time.monotonic() - t0
        try:
            drv.check_errors()
            out["error"] = None
        except DriveError as exc:
            out["error"] = str(exc)
    return out


def test_odrive_can_client_arms_commands_and_sees_the_watchdog():
    ch = new_channel()
    cfg = odrive_config(enable_watchdog=True, watchdog_timeout=0.3, heartbeat_ms=20.0,
                        encoder_ms=0.0)  # RTR only: the client mixes streamed and RTR answers
    with odrives(ch, cfg=cfg) as axes:
        out = asyncio.run(_arm_drive_and_starve(ch))
        axis = axes[0]
    assert out["armed_state"] == "CLOSED_LOOP_CONTROL"
    assert out["states_while_commanding"] == {"CLOSED_LOOP_CONTROL"}
    moved = out["end"]["Pos_Estimate"] - out["start"]["Pos_Estimate"]  # rev
    assert moved > 0.01, out
    assert out["end"]["Vel_Estimate"] > 0.05
    assert out["state_after"] == "IDLE"
    assert out["error"] == "Axis Error: WATCHDOG_TIMER_EXPIRED"
    assert axis.counts["Set_Input_Torque"] >= 40
    assert axis.counts["rtr_Get_Encoder_Estimates"] == 2


def _request(bus: can.BusABC, name: str, timeout: float = 1.0) -> dict[str, object]:
    m = THEIR_DBC.get_message_by_name(f"Axis1_{name}")
    bus.send(can.Message(arbitration_id=m.frame_id, is_remote_frame=True, dlc=8,
                         is_extended_id=False))
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is not None and msg.arbitration_id == m.frame_id and not msg.is_remote_frame:
            return m.decode(msg.data)
    raise AssertionError(f"no answer to {name}")


def _send(bus: can.BusABC, name: str, **values: object) -> None:
    m = THEIR_DBC.get_message_by_name(f"Axis1_{name}")
    full = {s.name: 0 for s in m.signals} | values
    bus.send(can.Message(arbitration_id=m.frame_id, data=m.encode(full), is_extended_id=False))


def test_odrive_dbc_through_cantools_reads_node_1():
    """Node 1 through ODrive's DBC, frame by frame: RTR answers, Iq and torques, Estop."""
    ch = new_channel()
    host = can.Bus(interface="virtual", channel=ch)
    try:
        with odrives(ch, nodes=(1,), cfg=odrive_config(encoder_ms=0.0)) as axes:
            _send(host, "Set_Controller_Mode", Control_Mode="TORQUE_CONTROL",
                  Input_Mode="PASSTHROUGH")
            _send(host, "Set_Axis_State", Axis_Requested_State="CLOSED_LOOP_CONTROL")
            _send(host, "Set_Input_Torque", Input_Torque=0.2)
            time.sleep(0.05)
            iq = _request(host, "Get_Iq")
            torques = _request(host, "Get_Torques")
            est = _request(host, "Get_Encoder_Estimates")
            _send(host, "Estop")
            time.sleep(0.05)
            err = _request(host, "Get_Error")
            kt = axes[1].cfg.axis.torque_constant
    finally:
        host.shutdown()
    assert iq["Iq_Setpoint"] == pytest.approx(0.2 / kt, rel=1e-6)
    assert iq["Iq_Measured"] == pytest.approx(0.2 / kt, rel=1e-6)
    assert torques["Torque_Target"] == pytest.approx(0.2, rel=1e-6)
    assert est["Vel_Estimate"] > 0.0
    assert err["Active_Errors"] == "ESTOP_REQUESTED"
    assert err["Disarm_Reason"] == "ESTOP_REQUESTED"


async def _position_then_velocity(channel: str) -> dict[str, object]:
    out: dict[str, object] = {}
    async with client(channel) as drv:
        drv.clear_errors()
        drv.set_controller_mode("POSITION_CONTROL", "PASSTHROUGH")  # most hosts' use
        await drv.set_axis_state("CLOSED_LOOP_CONTROL")
        # Gains for this motor (the firmware's defaults suit a small one: against the
        # plant's 17.5 A/(rad/s) of damping its integrator needs some 15 s to reach 0.1 rev/s).
        drv.set_vel_gains(2.0, 10.0)
        start = (await drv.get_encoder_estimates())["Pos_Estimate"]
        out["start"] = start
        drv.set_input_pos(start + 0.5)
        # Until settled at the set-point: the drive's own loop does the work, however long
        # this machine takes to run it.
        t0 = time.monotonic()
        est = await drv.get_encoder_estimates()
        while time.monotonic() - t0 < 30.0:
            await asyncio.sleep(0.05)
            est = await drv.get_encoder_estimates()
            if abs(est["Pos_Estimate"] - start - 0.5) < 2e-3 and abs(est["Vel_Estimate"]) < 0.02:
                break
        out["settled"] = est
        out["state"] = str(drv.axis_state)
        drv.set_controller_mode("VELOCITY_CONTROL", "PASSTHROUGH")
        drv.set_input_vel(0.1)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30.0:
            await asyncio.sleep(0.05)
            est = await drv.get_encoder_estimates()
            if abs(est["Vel_Estimate"] - 0.1) < 0.005:
                break
        out["running"] = est
        drv.set_axis_state_no_wait("IDLE")
    return out


def test_odrive_can_client_holds_a_position_and_a_velocity_through_the_drive_s_loops():
    """ODrive's position and velocity control (the firmware's cascade, emulated at 8 kHz):
    the published client sets a position 0.5 rev away, the axis gets there and stops against
    its stick-slip friction; then a velocity of 0.1 rev/s (the paper's speeds)."""
    ch = new_channel()
    with odrives(ch, cfg=odrive_config(heartbeat_ms=20.0, encoder_ms=0.0)) as axes:
        out = asyncio.run(_position_then_velocity(ch))
        axis = axes[0]
    assert out["state"] == "CLOSED_LOOP_CONTROL"
    settled = out["settled"]
    assert settled["Pos_Estimate"] - out["start"] == pytest.approx(0.5, abs=2e-3), out
    assert abs(settled["Vel_Estimate"]) < 0.02, out
    assert out["running"]["Vel_Estimate"] == pytest.approx(0.1, abs=0.005), out
    assert axis.counts["Set_Input_Pos"] == 1 and axis.counts["Set_Input_Vel"] == 1
    assert axis.counts["Set_Vel_Gains"] == 1 and axis.axis.vel_gain == 2.0
    assert axis.axis.refusals == 0
