"""sarcdump: candump-style inspection of sarcd traffic, decoded with the DBCs under dbc/.

SOURCE is a live bus channel (vcan0, can0, ...) or a recorded log: candump -L text (.log), or
any format python-can reads (.asc, .blf, .trc, ...). Each frame prints as candump -L prints it,
then the decoded message: name, node, signals with units and value-table names, in the drive
profile's own ID scheme (--profile: sarcd's native frames, CiA 402 over CANopen, ODrive CAN
Simple). Unknown IDs and frames that do not match the DBC are shown with the reason, never
dropped."""

from __future__ import annotations

import json
import logging
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import can

from sarcd import config
from sarcd.cli import top
from sarcd.cli.common import (
    EXIT_OK,
    EXIT_RUNTIME,
    EXIT_USAGE,
    Parser,
    int_range,
    missing_extra,
    non_negative,
    output_problem,
    positive,
    setup_logging,
)
from sarcd.daemon import DaemonConfig
from sarcd.daemon.settings import axes_of
from sarcd.host.bus import BusOpenError, open_bus
from sarcd.inspect.busstats import TrafficStats
from sarcd.inspect.candump import LogFormatError, format_line, read_log
from sarcd.inspect.decode import Decoded, Decoder, NativeDecoder
from sarcd.inspect.profiles import DECODERS
from sarcd.schema import ConfigError

if TYPE_CHECKING:
    import numpy as np

log = logging.getLogger("sarcdump")


# The nominal bitrates bus.bitrate allows (sarcd.yaml), for the bus load of --stats.
BITRATES = (10_000, 1_000_000)


def parser() -> Parser:
    p = Parser("sarcdump", __doc__.strip(), epilog="""filters (--filter, repeatable, any may match):
  NAME      a message name of the profile's DBC, e.g. DriveFeedback, TPDO1, Heartbeat
  0xID      a frame ID, e.g. 0x121
  node=N    every message of axis node N

profiles (--profile; default: the --config's link.kind, else native):
  native    sarcd's own frames (dbc/sarcd.dbc, function | 4-bit node)
  cia402    CANopen COB-IDs, function code + 7-bit node (dbc/cia402.dbc, node 1's frames)
  odrive    ODrive CAN Simple, node << 5 | command (dbc/odrive-cansimple.dbc)
  In every profile sarcd's own ControllerStatus/Telemetry/Effort are decoded as sarcd's
  (with --config, on its axes' nodes only). --top, and --plot from a log, read sarcd's
  native frames only.

examples:
  sarcdump vcan0
  sarcdump vcan0 --log session.log --duration 10 --quiet --stats
  sarcdump session.log --filter DriveFeedback --json
  sarcdump session.log --stats --bitrate 1000000
  sarcdump session.log --plot figures/     (or a sarcd --record CSV)
  sarcdump vcan0 --top                     (live table; q quits)
  sarcdump vcan0 --profile cia402 --filter node=3
  sarcdump session.log --top --json --replay-speed 0""")
    p.add_argument("source", help="bus channel (live) or log file")
    p.add_argument("--interface", default="socketcan",
                   help="python-can interface for a live channel (default socketcan)")
    p.add_argument("--profile", choices=tuple(DECODERS),
                   help="the drives' protocol: the ID scheme to decode with (see below)")
    p.add_argument("--dbc", help="DBC file (default: the profile's, under dbc/)")
    p.add_argument("--filter", action="append", default=[], metavar="F",
                   help="show only matching frames (see below)")
    p.add_argument("--json", action="store_true", help="one JSON object per frame on stdout")
    p.add_argument("--log", metavar="FILE", help="also write the frames as a candump -L log")
    p.add_argument("--stats", action="store_true",
                   help="per-message count, rate, jitter, bus load and counter gaps at the end")
    p.add_argument("--bitrate", type=int_range(BITRATES[0], BITRATES[1]), default=1_000_000,
                   metavar="N", help="bitrate for the bus load in --stats, "
                   f"{BITRATES[0]}..{BITRATES[1]} (default 1000000)")
    p.add_argument("--quiet", action="store_true", help="no per-frame lines")
    p.add_argument("--duration", type=positive, metavar="S", help="live: stop after S seconds")
    p.add_argument("--count", type=int_range(1), metavar="N", help="stop after N frames")
    p.add_argument("--plot", metavar="DIR", help="write the paper-style figures of the session "
                   "(from a log, or from a sarcd --record CSV as SOURCE); a log of several "
                   "nodes: each node's in DIR/nodeN/ and DIR/axes.png, one row per node "
                   "(--filter node=N for one)")
    p.add_argument("--config", metavar="FILE", help="sarcd.yaml of the session: its link "
                   "profile (--profile's default), its axes' nodes (where sarcd's own frames "
                   "come from), and for --plot its rate and each axis's trajectory and "
                   "encoder; default: the shipped defaults")
    top = p.add_argument_group("live view (--top)")
    top.add_argument("--top", action="store_true", help="a table of every node on the bus "
                     "(state, faults, rates, loop health, tracking, estimates), refreshed; "
                     "full-screen on a terminal, plain text otherwise, JSON lines with --json")
    top.add_argument("--interval", type=positive, default=0.5, metavar="S",
                     help="--top: seconds between snapshots (default 0.5)")
    top.add_argument("--window", type=positive, default=2.0, metavar="S",
                     help="--top: rates, jitter and bus load over the last S seconds (default 2)")
    top.add_argument("--vanish", type=positive, default=2.0, metavar="S",
                     help="--top: a node silent for S seconds is marked vanished (default 2)")
    top.add_argument("--replay-speed", type=non_negative, default=1.0, metavar="X",
                     help="--top on a log: replay at X times its own pace; 0 = as fast as it "
                          "reads (default 1)")
    return p


# Suffixes of the log formats read_log knows: a missing SOURCE with one is a file, not a bus.
LOG_SUFFIXES = {".log", ".candump", ".txt", ".asc", ".blf", ".trc", ".csv", ".mf4", ".db"}


def missing_file(source: str) -> bool:
    """SOURCE names a log (by its suffix) or a path (a separator, not a device), and there is
    no such file."""
    p = Path(source)
    looks = p.suffix.lower() in LOG_SUFFIXES or ("/" in source and not source.startswith("/dev/"))
    return looks and not p.exists()


class Filter:
    def __init__(self, specs: list[str], decoder: Decoder) -> None:
        self.names: set[str] = set()
        self.ids: set[int] = set()
        self.nodes: set[int] = set()
        for spec in specs:
            if spec.startswith("node="):
                self.nodes.add(self._int(spec, spec[5:], 10, "node=N: N a node id, e.g. node=1"))
            elif spec.lower().startswith("0x"):
                self.ids.add(self._int(spec, spec, 16, "0xID: a hexadecimal frame ID, e.g. "
                                                       "0x121"))
            elif spec in decoder.messages:
                self.names.add(spec)
            else:
                raise ValueError(f"--filter {spec!r}: not a message name "
                                 f"({', '.join(decoder.messages)}), 0xID or node=N")
        self.all = not specs

    @staticmethod
    def _int(spec: str, text: str, base: int, form: str) -> int:
        try:
            value = int(text, base)
        except ValueError:
            value = -1
        if value < 0:
            raise ValueError(f"--filter {spec!r}: expected {form}") from None
        return value

    def __call__(self, d: Decoded) -> bool:
        return self.all or d.msg.arbitration_id in self.ids or d.name in self.names or (
            d.node is not None and d.node in self.nodes)


def live(args: Any, idle: bool = False) -> Iterator[can.Message | None]:
    """The bus's frames until --duration or a signal; with ``idle``, None when none came in
    0.2 s (so a live view can refresh on a quiet bus)."""
    bus = open_bus(config.BusConfig(interface=args.interface, channel=args.source))
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    end = time.monotonic() + args.duration if args.duration else None
    try:
        while not stop and (end is None or time.monotonic() < end):
            msg = bus.recv(timeout=0.2)
            if msg is not None:
                if not isinstance(msg.channel, str):
                    msg.channel = args.source
                yield msg
            elif idle:
                yield None
    finally:
        bus.shutdown()


def print_stats(report: dict[str, Any], out: TextIO) -> None:
    def f(v: float | None, spec: str) -> str:
        return "-" if v is None else format(v, spec)
    out.write(f"{report['frames']} frames in {report['duration_s']:.3f} s, bus load "
              f"{f(report['bus_load_pct'], '.2f')}% at {report['bitrate']} bit/s"
              f"{', errors ' + str(report['errors']) if report['errors'] else ''}\n")
    out.write(f"{'message':24} {'count':>8} {'rate Hz':>9} {'jit p50 us':>10} "
              f"{'jit p99 us':>10} {'load %':>7} {'gaps':>5} {'lost':>5}\n")
    for key, m in report["messages"].items():
        out.write(f"{key:24} {m['count']:8d} {f(m['rate_hz'], '9.2f')} "
                  f"{f(m['jitter_us_p50'], '10.1f')} {f(m['jitter_us_p99'], '10.1f')} "
                  f"{f(m['bus_load_pct'], '7.3f')} {m['counter_gaps']:5d} "
                  f"{m['counter_lost']:5d}\n")


def records(decoded: list[Decoded], cfg: DaemonConfig) -> dict[int, dict[str, np.ndarray]]:
    """One record per node with closed-loop cycles in the frames, rebuilt with that axis's
    trajectory and encoder from ``cfg`` (a node it does not list takes its top level)."""
    from sarcd.inspect import logrecord

    axes = {a.node_id: a for a in axes_of(cfg)}
    nodes = sorted({d.node for d in decoded if d.name == "DriveFeedback" and d.node is not None})
    out = {}
    for node in nodes:
        ax = axes.get(node, cfg)
        cols = logrecord.from_frames(decoded, node, ax.counts_per_rev, 1.0 / cfg.loop.rate_hz,
                                     ax.trajectory)
        if len(cols["t"]):
            out[node] = cols
    return out


def plot(args: Any, decoded: list[Decoded], cfg: DaemonConfig) -> list[Path]:
    """The figures of every node decoded: one node's in DIR, several nodes' each in
    DIR/node<N>/ beside DIR/axes.png (one row per node)."""
    from sarcd.results import plots
    from sarcd.results.record import read_csv

    if Path(args.source).suffix.lower() == ".csv":
        return plots.render(read_csv(args.source), args.plot,
                            label=f"{cfg.controller.upper()} (CAN)")
    recs = records(decoded, cfg)
    if not recs:
        raise ValueError(f"no closed-loop cycles in {args.source} "
                         "(DriveFeedback and the enabled CurrentCommand with its counter)")
    axes = {a.node_id: a for a in axes_of(cfg)}
    labels = {n: f"{axes.get(n, cfg).controller.upper()} (CAN)" for n in recs}
    if len(recs) == 1:
        ((node, cols),) = recs.items()
        return plots.render(cols, args.plot, label=labels[node])
    return plots.render_axes(recs, args.plot, labels)


def profile_of(flag: str | None, cfg: DaemonConfig | None) -> str:
    """--profile, or the session's config's link profile; the two must agree."""
    if cfg is None:
        return flag or "native"
    if flag is not None and flag != cfg.link.kind:
        raise ValueError(f"--profile {flag}, but the --config's link.kind is {cfg.link.kind}")
    return cfg.link.kind


# What reading SOURCE can raise: a corrupt log or a bus that would not open, in words that
# name it already, or the system's error, which needs SOURCE beside it.
SOURCE_ERRORS = (LogFormatError, BusOpenError, OSError, can.CanError)


def source_failed(exc: Exception, source: str) -> int:
    if isinstance(exc, (LogFormatError, BusOpenError)):
        log.error("%s", exc)
    else:
        log.error("%s: %s", source, exc)
    return EXIT_RUNTIME


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    setup_logging(args.verbose)
    why = missing_extra("matplotlib", "plot") if args.plot else None
    if why:
        log.error("--plot: %s", why)
        return EXIT_USAGE
    try:
        cfg = config.load(DaemonConfig, args.config) if args.config else DaemonConfig()
        kind = profile_of(args.profile, cfg if args.config else None)
        nodes = [a.node_id for a in axes_of(cfg)] if args.config else None
        decoder = DECODERS[kind](args.dbc or DECODERS[kind].DEFAULT_DBC, own_nodes=nodes)
        filt = Filter(args.filter, decoder)
    except (OSError, ValueError, ConfigError) as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    if missing_file(args.source):
        log.error("%s: no such file", args.source)
        return EXIT_USAGE
    if args.top and (args.stats or args.plot or args.log):
        log.error("--top shows a live table: it does not combine with --stats, --plot or --log")
        return EXIT_USAGE
    why = output_problem("--log", args.log)
    if why:
        log.error("%s", why)
        return EXIT_USAGE
    is_file = Path(args.source).is_file()
    if args.plot and Path(args.source).suffix.lower() == ".csv":
        written = plot(args, [], cfg)
        log.info("wrote %d figures to %s", len(written), args.plot)
        return EXIT_OK
    native = decoder.proto if isinstance(decoder, NativeDecoder) else None
    if (args.top or args.plot) and native is None:
        # Both read sarcd's own frames: DriveStatus and ControllerStatus for the table, the
        # counter echo that pairs a command with its feedback for the figures.
        log.error("%s reads sarcd's native frames; with --profile %s, use --stats, or --plot "
                  "on the sarcd --record CSV", "--top" if args.top else "--plot", kind)
        return EXIT_USAGE
    if args.top and native is not None:
        try:
            top.run(read_log(args.source) if is_file else live(args, idle=True), native, filt,
                    args, replay=is_file)
        except SOURCE_ERRORS as exc:
            return source_failed(exc, args.source)
        return EXIT_OK
    stats = TrafficStats(args.bitrate)
    logfh = open(args.log, "w") if args.log else None  # noqa: SIM115
    decoded: list[Decoded] = []
    n = 0
    try:
        for msg in read_log(args.source) if is_file else live(args):
            d = decoder(msg)
            if not filt(d):
                continue
            line = format_line(msg, msg.channel if isinstance(msg.channel, str) else None)
            if logfh:
                logfh.write(line + "\n")
            if args.stats:
                stats.add(d)
            if args.plot:
                decoded.append(d)
            if not args.quiet:
                sys.stdout.write(json.dumps(d.as_json(line)) + "\n" if args.json
                                 else f"{line}  {d.text()}\n")
            n += 1
            if args.count and n >= args.count:
                break
    except SOURCE_ERRORS as exc:
        return source_failed(exc, args.source)
    finally:
        if logfh:
            logfh.close()
    if args.stats:
        report = stats.report()
        if args.json:
            sys.stdout.write(json.dumps({"stats": report}) + "\n")
        else:
            print_stats(report, sys.stdout)
    if args.plot:
        try:
            written = plot(args, decoded, cfg)
        except ValueError as exc:
            log.error("%s", exc)
            return EXIT_RUNTIME
        log.info("wrote %d figures to %s", len(written), args.plot)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
