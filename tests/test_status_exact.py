"""Daemon.send_status in the cia402 and odrive profiles, frame by frame, on a fake clock.

Those profiles have no heartbeat frame of sarcd's own, so the daemon sends ControllerStatus
itself beside ControllerTelemetry and ControllerEffort; each field here is set to a distinct
value and read back off the bus, and the status period is checked at its boundary.
"""

from __future__ import annotations

from dataclasses import replace

import can
import pytest

from sarcd.daemon import Daemon
from sarcd.frames.states import ControllerFault, ControllerState
from sarcd.link.cia402 import Cia402LinkConfig
from sarcd.link.odrive import ODriveLinkConfig
from sarcd.link.profiles import LinkSpec
from tests.harness import PROTO, daemon_config

NODE = 5
PARAMS = {"cia402": Cia402LinkConfig(), "odrive": ODriveLinkConfig()}


class Wire:
    """sarcd's bus, as a list of what it sent."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def take(self) -> list[tuple[str, int, dict[str, float]]]:
        out = []
        for m in self.sent:
            try:
                out.append(PROTO.decode(m.arbitration_id, bytes(m.data)))
            except ValueError:
                continue  # the profile's own frames
        self.sent.clear()
        return out


def daemon(profile: str) -> tuple[Daemon, Wire]:
    cfg = daemon_config(250.0)
    cfg = replace(cfg, link=LinkSpec(profile, PARAMS[profile]),
                  bus=replace(cfg.bus, node_id=NODE))
    wire = Wire()
    return Daemon(wire, cfg, clock=lambda: 0.0), wire  # type: ignore[arg-type]


@pytest.mark.parametrize("profile", ["cia402", "odrive"])
@pytest.mark.parametrize("fault,code", [(None, ControllerFault.NoFault),
                                        ("FeedbackLost", ControllerFault.FeedbackLost),
                                        ("HeartbeatLost", ControllerFault.DriveFault)])
def test_status_frames_carry_each_field(profile: str, fault: str | None,
                                        code: ControllerFault) -> None:
    d, wire = daemon(profile)
    axis = d.axes[0]
    d.state, d.fault = (ControllerState.Fault if fault else ControllerState.Running), fault
    d.sched.k, d.sched.skipped, d.sched.overruns = 200, 50, 7  # 150 of 200 slots run
    axis.law_state = axis.law_state._replace(J=1.234, Bk=22.5, tau_st=0.567)
    axis.missed_feedback, axis.rho = 9, 0.321
    axis.period_figures.add(0.002, 3.0)
    axis.period_figures.add(-0.002, -4.0)
    d.send_status(0.0)
    got = {name: (node, values) for name, node, values in wire.take()}
    assert set(got) == {"ControllerStatus", "ControllerTelemetry", "ControllerEffort"}
    assert {node for node, _ in got.values()} == {NODE}
    status, telemetry, effort = (got[n][1] for n in ("ControllerStatus", "ControllerTelemetry",
                                                     "ControllerEffort"))
    assert (status["State"], status["FaultCode"], status["Overruns"]) == (d.state, code, 7)
    assert status["J_hat"] == pytest.approx(1.234, abs=5e-4)
    assert status["tau_st_hat"] == pytest.approx(0.567, abs=5e-4)
    assert telemetry["CycleRate"] == pytest.approx(250.0 * 150 / 200, abs=0.05)
    assert telemetry["MissedFeedback"] == 9
    assert telemetry["ErrorRms"] == pytest.approx(0.002, abs=1e-7)
    assert effort["CurrentRms"] == pytest.approx(12.5 ** 0.5, abs=2e-3)
    assert effort["CurrentPeak"] == pytest.approx(4.0, abs=2e-3)
    assert effort["Bk_hat"] == pytest.approx(22.5, abs=5e-3)
    assert effort["rho_hat"] == pytest.approx(0.321, abs=5e-4)


def test_status_goes_out_once_per_status_period_from_its_first_call() -> None:
    d, wire = daemon("cia402")
    period = 1.0 / d.cfg.loop.status_rate_hz  # 10 Hz
    sent = []
    for now in (0.0, 0.5 * period, period - 1e-9, period, 1.5 * period, 2 * period):
        d.send_status(now)
        sent.append(sum(name == "ControllerStatus" for name, _, _ in wire.take()))
    assert sent == [1, 0, 0, 1, 0, 1]  # due at the period exactly, not before
