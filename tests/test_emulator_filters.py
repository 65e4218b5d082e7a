"""The emulator's receive filters: its drives' frames and the Sync reach it, nothing else."""

from __future__ import annotations

import can
import pytest

from drive_emulator import cli
from drive_emulator.node import receive_ids
from sarcd.config import BusConfig
from sarcd.frames.native import Protocol
from sarcd.host.bus import BusOpenError, open_bus

PROTO = Protocol()


def test_the_filter_holds_the_sync_and_every_frame_of_the_emulated_nodes_only() -> None:
    ids = set(receive_ids(PROTO, [1, 3]))
    assert PROTO["Sync"].frame_id(0) in ids
    for codec in PROTO.messages.values():
        assert codec.frame_id(1) in ids and codec.frame_id(3) in ids
        if not codec.every_node:
            assert codec.frame_id(2) not in ids
    assert len(ids) == 1 + 2 * (len(PROTO.messages) - 1)


def test_a_frame_on_another_id_never_reaches_a_filtered_bus() -> None:
    ch = "emulator-filters"
    rx = open_bus(BusConfig(interface="virtual", channel=ch), receive_ids(PROTO, [1]))
    tx = can.Bus(interface="virtual", channel=ch)
    try:
        junk = PROTO["CurrentCommand"].frame_id(2)
        for can_id in (0x7FF, junk, PROTO["Sync"].frame_id(0)):
            tx.send(can.Message(arbitration_id=can_id, data=bytes(1), is_extended_id=False))
        got = rx.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == PROTO["Sync"].frame_id(0)
        assert rx.recv(timeout=0.05) is None
    finally:
        rx.shutdown()
        tx.shutdown()


@pytest.mark.parametrize(("argv", "nodes"), [([], [1]), (["--nodes", "2,4"], [2, 4])])
def test_the_native_emulator_opens_its_bus_with_its_nodes_filters(
        monkeypatch: pytest.MonkeyPatch, argv: list[str], nodes: list[int]) -> None:
    seen = []

    def fake_open(cfg: BusConfig, ids: list[int] | None = None) -> can.BusABC:
        seen.append(ids)
        raise BusOpenError("stop here")

    monkeypatch.setattr(cli, "open_bus", fake_open)
    assert cli.main(["--interface", "virtual", "--iface", "x", *argv]) == cli.EXIT_RUNTIME
    assert seen == [receive_ids(PROTO, nodes)]


def test_other_profiles_open_their_bus_unfiltered(monkeypatch: pytest.MonkeyPatch) -> None:
    seen = []

    def fake_open(cfg: BusConfig, ids: list[int] | None = None) -> can.BusABC:
        seen.append(ids)
        raise BusOpenError("stop here")

    monkeypatch.setattr(cli, "open_bus", fake_open)
    assert cli.main(["--interface", "virtual", "--iface", "x", "--profile", "cia402"]) == \
        cli.EXIT_RUNTIME
    assert seen == [None]
