"""The drive node's faults, counted each time, and what it says when it trips."""

from __future__ import annotations

import logging

import can
import pytest

from drive_emulator.config import EmulatorConfig
from drive_emulator.node import DISABLED, ENABLED, FAULT, DriveNode
from tests.test_drive_node import cmd


def test_every_watchdog_trip_is_counted_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    bus = can.Bus(interface="virtual", channel="drive-node-exact")
    node = DriveNode(bus, EmulatorConfig())
    with caplog.at_level(logging.INFO, logger="drive-emulator"):
        for k in range(3):
            t = k * 0.1  # under the plant clock's catch-up bound: nothing dropped
            node.handle(cmd(2.0), t)
            assert node.state == ENABLED and node.output_current() == 2.0
            node.tick(t + 0.06)  # 60 ms without a command: past the 50 ms watchdog
            assert node.state == FAULT and node.output_current() == 0.0
            node.handle(cmd(0.0, enable=0), t + 0.07)
            assert node.state == DISABLED
    bus.shutdown()
    assert node.faults == {"CommandTimeout": 3}
    assert [r.getMessage() for r in caplog.records] == [
        "enabled", "fault CommandTimeout: output off until the controller disables and re-enables",
        "fault 1 cleared by disable"] * 3
