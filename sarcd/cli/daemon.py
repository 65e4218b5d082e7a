"""sarcd: the SARC servo daemon. Runs the controller at a fixed rate over a CAN bus, for one
axis or every axis of its config (axes:).

Each cycle it sends one Sync for every drive, waits for each drive's DriveFeedback, runs each
axis's law and sends each CurrentCommand. On SIGINT/SIGTERM, at --duration, or on a fault of any
axis it commands zero current and disables every drive before exiting. SIGHUP re-reads --config
and applies changed gains at a cycle boundary, keeping the adaptation; a file that is invalid or
changes anything else is rejected and the old configuration stays. Under systemd (Type=notify)
it reports READY once every axis has sent valid feedback, pings the watchdog from healthy
cycles, and sends STATUS lines."""

from __future__ import annotations

import logging
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from sarcd import config
from sarcd.cli.common import (
    EXIT_OK,
    EXIT_RUNTIME,
    EXIT_USAGE,
    Parser,
    add_realtime_flags,
    non_negative,
    output_problem,
    positive,
    realtime_from_flags,
    setup_logging,
    write_json,
)
from sarcd.daemon import RUNNING, STATE_NAMES, Daemon, DaemonConfig, StartupError, check
from sarcd.daemon.interlock import InterlockEngagedError, RestartInterlock, describe
from sarcd.daemon.settings import axes_of, link_frames
from sarcd.host import rt
from sarcd.host.bus import BusOpenError, open_bus
from sarcd.host.notify import Notifier
from sarcd.link.base import receive_ids
from sarcd.results.record import write_csv
from sarcd.schema import ConfigError

log = logging.getLogger("sarcd")


def parser() -> Parser:
    p = Parser("sarcd", __doc__.strip(), epilog="""examples:
  sarcd --iface vcan0 --duration 10 --summary out/summary.json --record out/record.csv
  sarcd --check-config /etc/sarcd/sarcd.yaml
  sarcd --check-config /etc/sarcd/sarcd.yaml --iface can0 --rate 500   (as it would start)
  sarcd --clear-interlock /var/lib/sarcd/can0/interlock.json   (after a trip, once checked)""")
    p.add_argument("--iface", metavar="CHANNEL", help="bus channel, e.g. can0 or vcan0 "
                   "(overrides bus.channel)")
    p.add_argument("--interface", help="python-can interface (overrides bus.interface; "
                   "default socketcan)")
    p.add_argument("--bitrate", type=int, metavar="N", help="bitrate in bit/s (bus.bitrate)")
    p.add_argument("--node-id", type=int, metavar="N", help="axis node id 0..15 (bus.node_id; "
                   "a config with axes: gives each axis its own)")
    p.add_argument("--rate", type=float, metavar="HZ", help="control rate (loop.rate_hz)")
    add_realtime_flags(p)
    p.add_argument("--config", metavar="FILE", help="sarcd.yaml (schema: config/sarcd.yaml)")
    p.add_argument("--check-config", metavar="FILE",
                   help="validate FILE, with the configuration flags given beside it "
                        "(--iface, --rate, ...), and exit 0 if usable, 2 if not; touches no bus")
    p.add_argument("--wait-bus", type=non_negative, metavar="S",
                   help="retry opening the bus for up to S seconds, with back-off (for a "
                        "service started before its interface is up); default: fail at once")
    p.add_argument("--duration", type=positive, metavar="S",
                   help="stop after S seconds of closed-loop control")
    p.add_argument("--summary", metavar="FILE", help="write the run's figures as JSON")
    p.add_argument("--json", action="store_true", help="print the summary JSON on stdout")
    p.add_argument("--restart-interlock", metavar="FILE",
                   help="refuse to start unless the run FILE records stopped in order in this "
                        "boot: after a trip, a crash, a kill or a reboot the drives stay as "
                        "they are until --clear-interlock. Locked for the whole run; written "
                        "once the bus is open, with the fault on a trip, \"stopped\" on exit "
                        "0. The systemd unit starts sarcd with it")
    p.add_argument("--clear-interlock", metavar="FILE",
                   help="say how the run FILE records ended, remove FILE and exit 0 (once "
                        "the machine has been checked); runs nothing")
    p.add_argument("--record", metavar="FILE", help="write the time series as CSV "
                   "(the sarc-sim --record format); with several axes one file per axis, "
                   "FILE's name with -nodeN before its suffix")
    return p


def build_config(args: Any, path: str | None = None) -> DaemonConfig:
    """``path`` (default --config) or the defaults, with the flags over it, checked."""
    path = path or args.config
    cfg = config.load(DaemonConfig, path) if path else DaemonConfig()
    cfg = with_flags(cfg, args, path)
    check(cfg, path or "defaults")
    return cfg


def with_flags(cfg: DaemonConfig, args: Any, path: str | None = None) -> DaemonConfig:
    if args.node_id is not None and cfg.axes:
        raise ConfigError("command line", "", f"--node-id applies to a config without axes: "
                                              f"({path or 'the config'} lists its axes, each "
                                              "with its node_id)")
    bus = config.override(cfg.bus, "command line", channel=args.iface, interface=args.interface,
                          bitrate=args.bitrate, node_id=args.node_id)
    loop = config.override(cfg.loop, "command line", rate_hz=args.rate)
    realtime = realtime_from_flags(cfg.realtime, args)
    return replace(cfg, bus=bus, loop=loop, realtime=realtime)


# What --check-config cannot take: it runs nothing, so these would be silently ignored.
RUN_ONLY = {"config": "--config", "duration": "--duration", "summary": "--summary",
            "json": "--json", "record": "--record", "wait_bus": "--wait-bus",
            "restart_interlock": "--restart-interlock"}


def refused_run_flags(args: Any, what: str, flags: dict[str, str]) -> bool:
    """Log, and say, whether any of ``flags`` (argument name -> flag) was given to an action
    that runs nothing, so would silently ignore them."""
    given = [flag for name, flag in flags.items()
             if getattr(args, name) is not None and getattr(args, name) is not False]
    if given:
        log.error("%s and runs nothing: %s %s not apply", what, ", ".join(given),
                  "does" if len(given) == 1 else "do")
    return bool(given)


def check_only(args: Any) -> int:
    """--check-config FILE: the configuration sarcd would start with (FILE and the flags),
    validated; no bus is opened."""
    if refused_run_flags(args, "--check-config validates a configuration", RUN_ONLY):
        return EXIT_USAGE
    try:
        build_config(args, args.check_config)
    except ConfigError as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    log.info("%s: valid", args.check_config)
    return EXIT_OK


def clear_interlock(args: Any) -> int:
    """--clear-interlock FILE: the operator's acknowledgement of the last run's end."""
    if refused_run_flags(args, "--clear-interlock clears an interlock",
                         {**RUN_ONLY, "check_config": "--check-config"}):
        return EXIT_USAGE
    interlock = RestartInterlock(Path(args.clear_interlock))
    try:
        record = interlock.clear()
    except (InterlockEngagedError, OSError) as exc:  # a run holds it, or the file system
        log.error("cannot clear the interlock: %s", exc)
        return EXIT_RUNTIME
    if record is None:
        log.info("%s: no interlock to clear", interlock.path)
    else:
        log.warning("%s cleared: %s", interlock.path, describe(record))
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    setup_logging(args.verbose)
    for flag, value in (("--clear-interlock", args.clear_interlock),
                        ("--restart-interlock", args.restart_interlock)):
        if value == "":  # an empty variable in a script: never "no interlock" by accident
            log.error("%s: an empty path", flag)
            return EXIT_USAGE
    if args.clear_interlock is not None:
        return clear_interlock(args)
    if args.check_config:
        return check_only(args)
    try:
        cfg = build_config(args)
    except ConfigError as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    for flag, target in (("--summary", args.summary), ("--record", args.record)):
        why = output_problem(flag, target)
        if why:
            log.error("%s", why)
            return EXIT_USAGE
    notifier = Notifier()
    if args.restart_interlock is None:
        return serve(args, cfg, notifier, None)
    interlock = RestartInterlock(Path(args.restart_interlock))
    try:
        interlock.acquire()  # another run on this file (or a clear) is refused from here
    except (InterlockEngagedError, OSError) as exc:  # OSError: the promise cannot be kept
        log.error("restart interlock: %s", exc)
        notifier.stopping("restart interlock not available")
        return EXIT_RUNTIME
    try:
        interlock.check()
        return serve(args, cfg, notifier, interlock)
    except InterlockEngagedError as exc:
        log.error("restart interlock: %s", exc)
        notifier.stopping("restart interlock engaged")
        return EXIT_RUNTIME
    finally:
        # Held for the process's life: released here only for a caller that goes on (tests).
        interlock.unlock()


def serve(args: Any, cfg: DaemonConfig, notifier: Notifier,
          interlock: RestartInterlock | None) -> int:
    """Open the bus and run the daemon until it stops; the interlock, if any, locked."""
    try:
        bus = open_with_retry(cfg, args.wait_bus or 0.0, notifier)
    except BusOpenError as exc:
        log.error("%s", exc)
        notifier.stopping(f"bus error: {exc}")
        return EXIT_RUNTIME  # no drive was touched: the record stays as it was
    if interlock is not None:
        try:
            interlock.engage("running", channel=cfg.bus.channel)
        except OSError as exc:
            log.error("restart interlock: cannot write %s: %s", interlock.path, exc)
            notifier.stopping("restart interlock not writable")
            bus.shutdown()
            return EXIT_RUNTIME

    def reload() -> DaemonConfig | None:
        if not args.config:
            log.error("reload rejected: sarcd was started without --config")
            return None
        notifier.reloading()
        try:
            new = build_config(args)
        except ConfigError as exc:
            log.error("reload rejected, running on the old configuration: %s", exc)
            new = None
        except Exception:  # a file the loader chokes on must not stop a running machine
            log.exception("reload rejected, running on the old configuration")
            new = None
        notifier.reloaded(f"state {STATE_NAMES[daemon.state]}")
        return new

    ids = [a.node_id for a in axes_of(cfg)]
    nodes = f"node{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))}"

    def on_state(state: int, name: str) -> None:
        if state == RUNNING:
            notifier.ready(f"Running: {nodes} on {cfg.bus.channel} at "
                           f"{cfg.loop.rate_hz:g} Hz")
        elif name in ("Fault", "Stopped"):
            notifier.stopping(f"{name}{': ' + daemon.fault if daemon.fault else ''}")
        else:
            notifier.status(f"state {name}")

    daemon = Daemon(bus, cfg, keep_all=bool(args.record), on_state=on_state,
                    on_healthy_cycle=notifier.watchdog, reload=reload)
    daemon.realtime = rt.apply(cfg.realtime)

    def stop(signum: int, _frame: Any) -> None:
        log.info("%s: stopping at the next cycle boundary", signal.Signals(signum).name)
        daemon.stop_requested = True

    def hup(_signum: int, _frame: Any) -> None:
        log.info("SIGHUP: reloading %s at the next cycle boundary", args.config)
        daemon.reload_requested = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGHUP, hup)
    for a in axes_of(cfg):
        log.info("node %d on %s %s at %g Hz, controller %s (%s)", a.node_id,
                 cfg.bus.interface, cfg.bus.channel, cfg.loop.rate_hz, a.controller, a.preset)
    try:
        rc = daemon.run(duration=args.duration)
    except StartupError:  # the daemon's fault line has said it
        rc = EXIT_RUNTIME
    finally:
        bus.shutdown()
        notifier.close()
    if interlock is not None:
        end_interlock(interlock, rc, daemon, cfg.bus.channel)
    report = daemon.summary()
    if args.summary:
        write_json(args.summary, report)
    if args.json:
        write_json("-", report)
    if args.record:
        for node, path in record_paths(args.record, [a.node for a in daemon.axes]).items():
            write_csv(path, daemon.axis(node).recorder.columns())
    log.info("%d cycles, %d overruns, %d missed feedback, latency p99 %s us, faults %s",
             report["cycles"], report["overruns"], report["missed_feedback"],
             report["latency_us"]["p99"], report["faults"] or "none")
    return rc


def end_interlock(interlock: RestartInterlock, rc: int, daemon: Daemon, channel: str) -> None:
    """An orderly end says so (a start in this boot passes); any other keeps it engaged, with
    the fault when there is one."""
    try:
        if rc == EXIT_OK:
            interlock.stopped()
        else:
            interlock.engage("fault", channel=channel, fault=daemon.fault or f"exit {rc}",
                             node=daemon.fault_node, detail=daemon.fault_detail)
            log.error("restart interlock kept at %s: clear it with `sarcd --clear-interlock "
                      "%s` once the machine has been checked", interlock.path, interlock.path)
    except OSError as exc:  # the "running" record stays: still engaged
        log.error("restart interlock: cannot update %s: %s", interlock.path, exc)


def record_paths(target: str, nodes: list[int]) -> dict[int, Path]:
    """``--record`` FILE for one axis; FILE-nodeN.csv (FILE's suffix kept) for several."""
    path = Path(target)
    if len(nodes) == 1:
        return {nodes[0]: path}
    return {n: path.with_name(f"{path.stem}-node{n}{path.suffix}") for n in nodes}


def open_with_retry(cfg: DaemonConfig, wait_s: float, notifier: Notifier) -> Any:
    """Open the bus, receiving only the axes' frames (kernel filters on SocketCAN); with
    ``wait_s`` > 0 retry with doubling back-off, logging each try."""
    deadline = time.monotonic() + wait_s
    delay = 0.1
    ids = receive_ids(link_frames(cfg))
    while True:
        try:
            return open_bus(cfg.bus, ids)
        except BusOpenError as exc:
            left = deadline - time.monotonic()
            if left <= 0:
                raise
            delay = min(delay, left)
            log.warning("%s; retrying in %.1f s", exc, delay)
            notifier.status(f"waiting for {cfg.bus.channel}: {exc}")
            time.sleep(delay)
            delay = min(delay * 2, 5.0)


if __name__ == "__main__":
    sys.exit(main())
