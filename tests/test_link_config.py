"""sarcd.yaml's ``link:`` choice: the profile's parameters through the schema, the node range
each profile can address, the frames it puts on the bus (bus load, receive filters), and the
telemetry frames kept clear of the profile's IDs."""

from __future__ import annotations

import json
import logging
from typing import Any

import can
import pytest

from drive_emulator import cli as emulator
from drive_emulator.config import EmulatorConfig
from sarcd import config
from sarcd.daemon.settings import DaemonConfig, bus_load_pct, link_frames
from sarcd.link.base import receive_ids
from sarcd.link.cia402 import Cia402Link
from sarcd.link.native import NativeLink
from sarcd.link.odrive import ODriveLink
from sarcd.link.profiles import PROFILES, make_link
from sarcd.schema import ConfigError
from tests.harness import new_channel, refuse_sends


def load(data: dict[str, Any]) -> DaemonConfig:
    return config.from_dict(DaemonConfig, data, "sarcd.yaml")


def test_native_is_the_default_and_the_profiles_take_their_own_parameters() -> None:
    assert load({}).link.kind == "native"
    cia = load({"link": {"kind": "cia402", "master_id": 100, "stop": "disable_operation"}})
    assert (cia.link.params.master_id, cia.link.params.stop) == (100, "disable_operation")
    od = load({"link": {"kind": "odrive", "sampling": "rtr", "torque_constant": 0.08}})
    assert (od.link.params.sampling, od.link.params.torque_constant) == ("rtr", 0.08)


@pytest.mark.parametrize(("data", "key", "reason"), [
    ({"link": {"kind": "spi"}}, "link.kind", "must be one of native, cia402, odrive"),
    ({"link": {"kind": "cia402", "sampling": "rtr"}}, "link.sampling", "unknown key"),
    ({"link": {"kind": "odrive", "heartbeat_timeout": 0.05}}, "link",
     "heartbeat_timeout must exceed"),
    ({"bus": {"node_id": 16}}, "bus.node_id", "at most 15 for the native profile"),
    ({"link": {"kind": "cia402"}, "bus": {"node_id": 0}}, "bus.node_id",
     "at least 1 and at most 127 for the cia402 profile"),
    ({"link": {"kind": "odrive"}, "axes": [{"node_id": 3}, {"node_id": 64}]}, "axes[1].node_id",
     "at most 63 for the odrive profile"),
    ({"link": {"kind": "cia402"}, "axes": [{"node_id": 1}, {"node_id": 20}]}, "axes[1].node_id",
     "telemetry frames carry the node in 4 bits"),
    # sarcd's CANopen heartbeat 0x700 + 17 is node 1's ControllerStatus 0x711.
    ({"link": {"kind": "cia402", "master_id": 17}}, "link", "0x711 collide"),
])
def test_profile_errors_name_the_key(data: dict[str, Any], key: str, reason: str) -> None:
    with pytest.raises(ConfigError) as e:
        load(data)
    assert e.value.key == key and reason in str(e.value)
    assert str(e.value).startswith(f"sarcd.yaml: {key}: ")


def test_cia402_and_odrive_accept_their_wider_node_ranges() -> None:
    assert load({"link": {"kind": "cia402"}, "bus": {"node_id": 15}}).bus.node_id == 15
    assert load({"link": {"kind": "odrive"}, "bus": {"node_id": 0}}).bus.node_id == 0
    assert load({"link": {"kind": "cia402", "master_id": 18}, "bus": {"node_id": 3}})


def test_receive_filters_follow_the_profile() -> None:
    cia = load({"link": {"kind": "cia402"}, "bus": {"node_id": 5}})
    # SYNC and RPDO (another master's), EMCY, both TPDOs, SDO replies, the drive's heartbeat.
    assert receive_ids(link_frames(cia)) == [0x080, 0x085, 0x185, 0x205, 0x285, 0x585, 0x705]
    od = load({"link": {"kind": "odrive"}, "bus": {"node_id": 5}})
    # Heartbeat and estimates; Set_Axis_State, Set_Controller_Mode, Set_Input_Pos,
    # Set_Input_Vel and Set_Input_Torque from another host (a conflict).
    assert receive_ids(link_frames(od)) == [5 << 5 | 0x01, 5 << 5 | 0x07, 5 << 5 | 0x09,
                                            5 << 5 | 0x0B, 5 << 5 | 0x0C, 5 << 5 | 0x0D,
                                            5 << 5 | 0x0E]


def test_bus_load_counts_the_profile_frames_and_our_telemetry() -> None:
    cia = load({"link": {"kind": "cia402"}, "loop": {"rate_hz": 1000.0}})
    # Per cycle: SYNC 0 bytes (55 bits worst case), RPDO1 4 (95), TPDO1 6 (115), TPDO2 6 (115);
    # 10 Hz each our ControllerStatus and both telemetry frames, 8 bytes (135), and the two
    # CANopen heartbeats, 1 byte (65), at 10 Hz.
    assert bus_load_pct(cia) == pytest.approx((380 * 1000 + 3 * 135 * 10 + 2 * 65 * 10) / 1e4)
    od = load({"link": {"kind": "odrive"}, "loop": {"rate_hz": 1000.0}})
    # Set_Input_Torque per cycle and the estimates every 1 ms, 8 bytes; heartbeat at 10 Hz.
    assert bus_load_pct(od) == pytest.approx((2 * 135 * 1000 + 135 * 10 + 3 * 135 * 10) / 1e4)


@pytest.mark.parametrize("kind, link_type", [("native", NativeLink), ("cia402", Cia402Link),
                                             ("odrive", ODriveLink)])
def test_the_daemon_builds_the_chosen_link_for_its_nodes(kind: str, link_type: type) -> None:
    cfg = load({"link": {"kind": kind}})
    link = make_link(cfg.link, None, {1: 4096, 3: 4096}, 1e-3, 10.0, clock=lambda: 0.0)
    assert type(link) is link_type and link.nodes == (1, 3)
    assert PROFILES[kind] == (type(cfg.link.params), link_type)
    if kind != "native":  # native's section is empty: it reads the other sections
        assert link.cfg == cfg.link.params


def test_emulator_profile_and_its_node_range(capsys: pytest.CaptureFixture[str]) -> None:
    emu = config.from_dict(EmulatorConfig, {"profile": {"kind": "odrive", "heartbeat_ms": 20}},
                           "emulator.yaml")
    # The ODrive's encoder stream defaults to sarcd's odrive link's 1 ms, its plant is plant:.
    assert (emu.profile.params.encoder_ms, emu.profile.params.heartbeat_ms) == (1.0, 20.0)
    with pytest.raises(ConfigError, match=r"emulator.yaml: axes\[0\].node_id: node 0 is "
                                          "outside 1..127, the cia402"):
        config.from_dict(EmulatorConfig, {"profile": {"kind": "cia402"},
                                          "axes": [{"node_id": 0}]}, "emulator.yaml")
    assert emulator.main(["--interface", "virtual", "--profile", "cia402", "--nodes",
                          "1,200"]) == 2
    assert "--nodes: node 200 is outside 1..127" in capsys.readouterr().err
    assert emulator.main(["--interface", "virtual", "--profile", "odrive",
                          "--inject", "fault_at_s=1"]) == 2


@pytest.mark.parametrize(("data", "key"), [
    ({"profile": {"kind": "cia402"}, "drive": {"watchdog_ms": 20.0}}, "drive"),
    ({"profile": {"kind": "odrive"}, "faults": {"drop_fraction": 0.5}}, "faults"),
    ({"profile": {"kind": "cia402"}, "axes": [{"node_id": 1},
                                              {"node_id": 2, "faults": {"fault_at_s": 1.0}}]},
     "axes[1].faults"),
    ({"profile": {"kind": "odrive"}, "axes": [{"node_id": 3, "drive": {"overcurrent": 20.0}}]},
     "axes[0].drive"),
    ({"profile": {"kind": "odrive", "plant": {"current_limit": 5.0}}}, "profile.plant"),
])
def test_emulator_refuses_what_the_profile_would_ignore(data: dict[str, Any], key: str) -> None:
    # The native drive's watchdog and injected faults, under a profile that has neither, would
    # leave an operator believing a watchdog of 20 ms or a 50 % feedback loss is on.
    with pytest.raises(ConfigError) as e:
        config.from_dict(EmulatorConfig, data, "emulator.yaml")
    assert e.value.key == key
    native = {k: v for k, v in data.items() if k != "profile"}
    if "plant" not in data["profile"]:  # the same sections are the native drive's own
        config.from_dict(EmulatorConfig, native, "emulator.yaml")


def test_emulator_refuses_native_sections_under_a_profile_flag(
        tmp_path: Any, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "emulator.yaml"
    cfg.write_text("drive: {watchdog_ms: 20}\n")
    assert emulator.main(["--interface", "virtual", "--config", str(cfg), "--profile",
                          "cia402", "--duration", "0.1"]) == 2
    assert f"{cfg} with --profile cia402: drive: the cia402 profile does not use the native " \
        "drive's drive: section" in capsys.readouterr().err


@pytest.mark.parametrize("profile", ["cia402", "odrive"])
def test_emulator_serves_the_profile_and_reports_by_node(
        profile: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert emulator.main(["--interface", "virtual", "--iface", new_channel(), "--profile",
                          profile, "--nodes", "3,4", "--duration", "0.3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["profile"] == profile and sorted(out["nodes"]) == ["3", "4"]
    if profile == "odrive":  # streaming on their own clock, with no host on the bus
        assert all(n["frames"]["tx_Get_Encoder_Estimates"] > 0 for n in out["nodes"].values())
    else:  # booted and waiting for a master
        assert {n["state"] for n in out["nodes"].values()} == {"SWITCH ON DISABLED"}


def test_a_link_built_without_the_daemon_logs_a_refused_send(caplog, monkeypatch) -> None:
    bus = can.Bus(interface="virtual", channel=new_channel())
    try:
        link = make_link(load({}).link, bus, {1: 4096}, 1e-3, 10.0, clock=lambda: 0.0)
        refuse_sends(monkeypatch, bus)
        with caplog.at_level(logging.WARNING, logger="sarcd.link"):
            link.command(1, 0.5, True)
        assert caplog.messages == ["send CurrentCommand failed: Transmit buffer full"]
        assert link.send_errors == 1
    finally:
        bus.shutdown()
