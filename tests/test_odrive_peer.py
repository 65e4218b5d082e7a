"""The emulated ODrive against a host that is not ours: the published ``odrive-can`` client
(ROX Automation, PyPI) and ODrive's own DBC that it ships, read with cantools."""

from __future__ import annotations

import asyncio
import time

import can
import pytest

from tests.harness import new_channel
from tests.odrive_harness import odrive_config, odrives

odrive_can = pytest.importorskip("odrive_can", reason="odrive-can needs Python >= 3.11")
from odrive_can.odrive import DriveError  # noqa: E402
from odrive_can.utils import get_dbc  # noqa: E402

THEIR_DBC = get_dbc()  # odrive-cansimple-0.6.10.dbc, as published by ODrive


async def _arm_drive_and_starve(channel: str) -> dict[str, object]:
    bus = can.Bus(interface="virtual", channel=channel)
    drv = odrive_can.ODriveCAN(axis_id=0, can_bus=bus)
    out: dict[str, object] = {}
    await drv.start()
    try:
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
    finally:
        drv.stop()
        bus.shutdown()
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
