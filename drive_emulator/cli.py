"""drive-emulator: a simulated DC motor drive with stick-slip friction behind the sarcd frames.

It answers each Sync with DriveFeedback (encoder counts, drive velocity estimate) and holds each
CurrentCommand until the next. A command watchdog (default 50 ms) turns the output off and
latches the CommandTimeout fault until the controller disables and re-enables."""

from __future__ import annotations

import json
import logging
import signal
import sys
import time
from dataclasses import fields, replace
from typing import Any

import yaml

from drive_emulator.config import EmulatorConfig
from drive_emulator.faults import FaultConfig
from drive_emulator.node import DriveNode
from sarcd import config, rt
from sarcd.bus import BusOpenError, open_bus
from sarcd.cli.common import (
    EXIT_OK,
    EXIT_RUNTIME,
    EXIT_USAGE,
    Parser,
    add_realtime_flags,
    realtime_from_flags,
    setup_logging,
)
from sarcd.schema import ConfigError, as_dict, build

log = logging.getLogger("drive-emulator")


def parser() -> Parser:
    p = Parser("drive-emulator", __doc__.strip(),
               epilog="example: drive-emulator --iface vcan0 --config config/emulator.yaml")
    p.add_argument("--iface", metavar="CHANNEL", help="bus channel (bus.channel)")
    p.add_argument("--interface", help="python-can interface (bus.interface)")
    p.add_argument("--node-id", type=int, metavar="N", help="axis node id 0..15")
    add_realtime_flags(p)
    p.add_argument("--plant-rate", type=float, metavar="HZ",
                   help="plant integration rate (plant.rate_hz); lower it only on a machine too "
                        "slow to integrate 20 kHz in real time")
    p.add_argument("--config", metavar="FILE", help="emulator.yaml")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--inject", action="append", default=[], metavar="KEY=VALUE",
                   help="fault injection, overriding the faults: section (repeatable), e.g. "
                        "--inject drop_fraction=0.01 --inject fault_at_s=2; keys: "
                        + ", ".join(f.name for f in fields(FaultConfig)))
    p.add_argument("--json", action="store_true",
                   help="print frame, fault and injection counts as JSON")
    return p


def parse_inject(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError("--inject", item, "expected KEY=VALUE")
        out[key] = yaml.safe_load(value)
    return out


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        cfg = (build(EmulatorConfig, config.read_yaml(args.config), args.config)
               if args.config else EmulatorConfig())
        cfg = replace(cfg, bus=config.override(cfg.bus, "command line", channel=args.iface,
                                               interface=args.interface, node_id=args.node_id),
                      realtime=realtime_from_flags(cfg.realtime, args),
                      plant=config.override(cfg.plant, "command line", rate_hz=args.plant_rate),
                      faults=config.override(cfg.faults, "--inject",
                                             **parse_inject(args.inject)))
    except ConfigError as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    try:
        bus = open_bus(cfg.bus)
    except BusOpenError as exc:
        log.error("%s", exc)
        return EXIT_RUNTIME
    stopping = []

    def stop(signum: int, _frame: Any) -> None:
        stopping.append(signum)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    node = DriveNode(bus, cfg)
    if node.inject.active:
        log.warning("FAULT INJECTION ACTIVE: %s", {k: v for k, v in as_dict(cfg.faults).items()
                                                   if v != getattr(FaultConfig(), k)})
    rt.apply(cfg.realtime)
    log.info("node %d on %s %s, plant at %g Hz", cfg.bus.node_id, cfg.bus.interface,
             cfg.bus.channel, cfg.plant.rate_hz)
    started = time.monotonic()
    try:
        node.run(lambda: bool(stopping), args.duration)
    finally:
        bus.shutdown()
    if args.json:
        sys.stdout.write(json.dumps({"frames": dict(node.counts), "faults": dict(node.faults),
                                     "injected": dict(node.inject.injected),
                                     "state": node.state, "cpu_s": time.process_time(),
                                     "wall_s": time.monotonic() - started}) + "\n")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
