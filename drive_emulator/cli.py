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

from drive_emulator.config import DriveProfile, EmulatorConfig, check_nodes, drives_of
from drive_emulator.faults import FaultConfig
from drive_emulator.profiles import KINDS, PROFILES
from sarcd import config
from sarcd.cli.common import (
    EXIT_OK,
    EXIT_RUNTIME,
    EXIT_USAGE,
    Parser,
    add_realtime_flags,
    positive,
    realtime_from_flags,
    setup_logging,
)
from sarcd.host import rt
from sarcd.host.bus import BusOpenError, open_bus
from sarcd.schema import ConfigError

log = logging.getLogger("drive-emulator")


def parser() -> Parser:
    p = Parser("drive-emulator", __doc__.strip(),
               epilog="example: drive-emulator --iface vcan0 --config config/emulator.yaml")
    p.add_argument("--iface", metavar="CHANNEL", help="bus channel (bus.channel)")
    p.add_argument("--interface", help="python-can interface (bus.interface)")
    p.add_argument("--profile", choices=tuple(KINDS),
                   help="what the drives speak (profile.kind; another kind than the config's "
                        "takes that kind's defaults); default native")
    p.add_argument("--node-id", type=int, metavar="N",
                   help="axis node id (native 0..15, cia402 1..127, odrive 0..63; a config "
                        "with axes: gives each drive its own, --nodes picks among them)")
    p.add_argument("--nodes", type=lambda v: tuple(int(c) for c in v.split(",")),
                   metavar="N[,N...]", help="emulate these drives in one process, each its own "
                   "plant, watchdog and faults (its axes: entry in --config, else the top "
                   "level); default: the config's axes:, else --node-id")
    add_realtime_flags(p)
    p.add_argument("--plant-rate", type=float, metavar="HZ",
                   help="plant integration rate (plant.rate_hz); lower it only on a machine too "
                        "slow to integrate 20 kHz in real time")
    p.add_argument("--config", metavar="FILE", help="emulator.yaml")
    p.add_argument("--duration", type=positive, metavar="S", help="stop after S seconds")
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
        if key in out:
            raise ConfigError("--inject", item, f"key {key!r} given twice")
        out[key] = config.parse_yaml(value, "--inject", item)
    return out


def with_flags(cfg: EmulatorConfig, args: Any) -> EmulatorConfig:
    """The configuration with --iface, --interface, --node-id, --profile and the real-time
    flags over it; a node id is checked against the profile it will speak."""
    if args.node_id is not None and cfg.axes:
        raise ConfigError("command line", "", f"--node-id applies to a config without axes: "
                                              f"({args.config} lists its drives, each with its "
                                              "node_id; --nodes picks among them)")
    if args.node_id is not None and args.nodes:
        raise ConfigError("command line", "", "--node-id and --nodes do not combine (--nodes "
                                              "gives every node id)")
    profile = cfg.profile
    if args.profile is not None and args.profile != profile.kind:
        profile = DriveProfile(args.profile, KINDS[args.profile]())
    if args.node_id is not None:
        check_nodes(profile.kind, (args.node_id,), "command line", "--node-id")
    bus = config.override(cfg.bus, "command line", channel=args.iface,
                          interface=args.interface, node_id=args.node_id)
    try:
        return replace(cfg, bus=bus, profile=profile,
                       realtime=realtime_from_flags(cfg.realtime, args))
    except ConfigError as exc:  # the file's node ids against --profile
        if exc.source:
            raise
        raise ConfigError(f"{args.config or 'defaults'} with --profile {profile.kind}", exc.key,
                          exc.reason) from None


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        cfg = config.load(EmulatorConfig, args.config) if args.config else EmulatorConfig()
        cfg = with_flags(cfg, args)
        inject = parse_inject(args.inject)  # flags apply to every emulated drive
        served = PROFILES[cfg.profile.kind]
        if inject and not served.native_sections:
            raise ConfigError("--inject", "", "fault injection is the native profile's")
        check_nodes(cfg.profile.kind, args.nodes or (cfg.bus.node_id,), "command line",
                    "--nodes" if args.nodes else "--node-id")
        drives = [replace(d, plant=config.override(d.plant, "command line",
                                                   rate_hz=args.plant_rate),
                          faults=config.override(d.faults, "--inject", **inject))
                  for d in drives_of(cfg, args.nodes)]
    except ConfigError as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    if args.nodes is not None and len(set(args.nodes)) != len(args.nodes):
        log.error("--nodes: a node id given twice")
        return EXIT_USAGE
    node_ids = [d.bus.node_id for d in drives]
    try:
        bus = open_bus(cfg.bus, served.receive_ids(node_ids) if served.receive_ids else None)
    except BusOpenError as exc:
        log.error("%s", exc)
        return EXIT_RUNTIME
    stopping = []

    def stop(signum: int, _frame: Any) -> None:
        stopping.append(signum)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    realtime = rt.apply(cfg.realtime)
    log.info("node%s %s on %s %s, %s profile, plant at %s Hz", "s" if len(drives) > 1 else "",
             ", ".join(map(str, node_ids)), cfg.bus.interface, cfg.bus.channel,
             cfg.profile.kind, ", ".join(f"{d.plant.rate_hz:g}" for d in drives))
    started = time.monotonic()

    def done() -> bool:
        return bool(stopping) or (args.duration is not None
                                  and time.monotonic() - started >= args.duration)

    try:
        per_node = served.emulate(bus, cfg.profile.params, drives, done)
    except BusOpenError as exc:  # a further axis's own connection
        log.error("%s", exc)
        return EXIT_RUNTIME
    finally:
        bus.shutdown()
    if args.json:
        # The first node's report at the top level too, as from a one-drive emulator.
        out = {**per_node[str(node_ids[0])], "profile": cfg.profile.kind, "nodes": per_node,
               "cpu_s": time.process_time(), "wall_s": time.monotonic() - started,
               "realtime": realtime}
        sys.stdout.write(json.dumps(out) + "\n")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
