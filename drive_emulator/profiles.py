"""``drive-emulator --profile cia402|odrive``: the emulated CiA 402 drives or ODrive axes, each
on its own plant (the emulator's ``plant:``, per node from ``axes:``), served until stopped."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import can

from drive_emulator.cia402 import Cia402Drive, serve
from drive_emulator.config import EmulatorConfig
from drive_emulator.odrive import ODriveAxis
from sarcd.host.bus import open_bus


def serve_profile(bus: can.BusABC, cfg: EmulatorConfig, drives: Sequence[EmulatorConfig],
                  should_stop: Callable[[], bool], duration: float | None,
                  clock: Callable[[], float] = time.monotonic) -> dict[str, dict[str, Any]]:
    """Serve ``drives`` (one single-drive config each, from ``drives_of``) in ``cfg``'s
    profile until ``should_stop()`` or ``duration`` s; what each did, by node."""
    start = clock()

    def done() -> bool:
        return should_stop() or (duration is not None and clock() - start >= duration)

    if cfg.profile.kind == "cia402":
        nodes = [Cia402Drive(bus, d.bus.node_id, cfg.profile.params, d.plant, clock=clock)
                 for d in drives]
        serve(bus, nodes, done, clock)
        return {str(n.id): {"frames": dict(n.counts), "state": n.power.state.value,
                            "emcy": [f"0x{c:04X}" for c in n.emcy_sent]} for n in nodes}
    # One bus connection and one thread per axis, as an ODrive has its own CAN controller.
    buses = [bus] + [open_bus(cfg.bus) for _ in drives[1:]]
    axes = [ODriveAxis(b, d.bus.node_id, replace(cfg.profile.params, plant=d.plant), clock)
            for b, d in zip(buses, drives, strict=True)]
    threads = [threading.Thread(target=a.run, args=(done,), name=f"odrive-{a.node_id}",
                                daemon=True) for a in axes]
    try:
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    finally:
        for b in buses[1:]:
            b.shutdown()
    return {str(a.node_id): {"frames": dict(a.counts), "state": a.axis.state,
                             "errors": a.axis.active_errors | a.axis.disarm_reason} for a in axes}
