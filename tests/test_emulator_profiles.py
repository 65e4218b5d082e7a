"""The emulator's profile registry (drive_emulator.profiles): one emulated drive per profile
sarcd speaks, each served by its own ``emulate``, and the CLI's one path through them."""

from __future__ import annotations

import json
import logging
from dataclasses import replace

import can
import pytest

from drive_emulator import bank, cli
from drive_emulator.config import EmulatorConfig, drives_of
from drive_emulator.faults import FaultConfig
from drive_emulator.profiles import KINDS, PROFILES
from sarcd import config
from sarcd.frames.states import DriveState
from sarcd.link import profiles as link_profiles
from tests.harness import PROTO, new_channel


def test_every_profile_sarcd_speaks_has_an_emulated_drive() -> None:
    # A profile on one side only is a daemon that cannot be rehearsed, or a drive nobody drives.
    assert list(KINDS) == list(link_profiles.KINDS)
    assert [k for k, e in PROFILES.items() if e.native_sections] == ["native"]


def stop_after(calls: int):
    seen = []

    def should_stop() -> bool:
        seen.append(None)
        return len(seen) > calls
    return should_stop


def test_native_emulate_serves_each_drive_and_warns_of_injected_faults(
        caplog: pytest.LogCaptureFixture) -> None:
    cfg = config.from_dict(EmulatorConfig, {"axes": [
        {"node_id": 2, "faults": {"drop_fraction": 0.5}}, {"node_id": 3}]}, "emulator.yaml")
    channel = new_channel()
    bus = can.Bus(interface="virtual", channel=channel)
    host = can.Bus(interface="virtual", channel=channel)
    try:
        fid, data = PROTO.encode("Sync", {"Counter": 7})
        host.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        with caplog.at_level(logging.WARNING, logger="drive-emulator"):
            out = bank.emulate(bus, bank.NativeDrive(), drives_of(cfg), stop_after(3))
        answers = [PROTO.decode(m.arbitration_id, bytes(m.data))
                   for m in iter(lambda: host.recv(timeout=0.0), None)]
    finally:
        bus.shutdown()
        host.shutdown()
    assert caplog.messages == ["FAULT INJECTION ACTIVE on node 2: {'drop_fraction': 0.5}"]
    assert sorted(out) == ["2", "3"]
    # The one Sync reached both drives, and each answered it (a disabled drive too).
    assert [out[n]["frames"]["sync"] for n in ("2", "3")] == [1, 1]
    assert sorted((node, v["Counter"]) for name, node, v in answers
                  if name == "DriveFeedback") == [(2, 7), (3, 7)]
    assert {out[n]["state"] for n in out} == {DriveState.Disabled}
    assert out["3"]["injected"] == {} and out["3"]["faults"] == {}


def test_the_cli_reports_every_profile_the_same_way(capsys: pytest.CaptureFixture[str]) -> None:
    for kind, nodes in (("native", "1,2"), ("cia402", "5,6"), ("odrive", "1,2")):
        assert cli.main(["--interface", "virtual", "--iface", new_channel(), "--profile", kind,
                         "--nodes", nodes, "--duration", "0.2", "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        first = nodes.split(",")[0]
        assert out["profile"] == kind and list(out["nodes"]) == nodes.split(",")
        # The first node's report at the top level, as a one-drive emulator's.
        assert {k: out[k] for k in out["nodes"][first]} == out["nodes"][first]
        assert out["wall_s"] >= 0.2 and out["cpu_s"] > 0.0


def test_an_odrive_axis_past_the_first_that_cannot_open_its_bus_is_a_runtime_error(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from drive_emulator import odrive
    from sarcd.host.bus import BusOpenError

    def refuse(_cfg: object, _ids: object = None) -> can.BusABC:
        raise BusOpenError("no such channel")

    monkeypatch.setattr(odrive, "open_bus", refuse)
    assert cli.main(["--interface", "virtual", "--iface", new_channel(), "--profile", "odrive",
                     "--nodes", "1,2", "--duration", "5"]) == cli.EXIT_RUNTIME
    assert "no such channel" in capsys.readouterr().err


def test_fault_injection_is_refused_where_the_profile_has_none() -> None:
    for kind, e in PROFILES.items():
        rc = cli.main(["--interface", "virtual", "--iface", new_channel(), "--profile", kind,
                       "--inject", "fault_at_s=1", "--duration", "0.05"])
        assert rc == (cli.EXIT_OK if e.native_sections else cli.EXIT_USAGE), kind
    # The faults: section the same way, named by the schema.
    with pytest.raises(config.ConfigError, match="the odrive profile does not use"):
        replace(EmulatorConfig(), faults=FaultConfig(fault_at_s=1.0),
                profile=config.from_dict(EmulatorConfig, {"profile": {"kind": "odrive"}},
                                         "x").profile)
