"""sarcd.yaml: the bus, the loop, and one or more axes; the checks that need several keys."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from sarcd import config
from sarcd.daemon.telemetry import telemetry_frames
from sarcd.frames.native import native_protocol
from sarcd.host.rt import RealtimeConfig
from sarcd.inspect.busstats import worst_case_bits
from sarcd.link.base import FrameSpec
from sarcd.link.profiles import KINDS, NATIVE, NODE_RANGE, LinkSpec, link_class, profile_frames
from sarcd.schema import ConfigError, option

# The telemetry frames (dbc/sarcd.dbc) carry the node in the low 4 bits of their IDs, in every
# profile: an axis above 15 would alias another axis's telemetry.
TELEMETRY_NODES = (0, 15)


@dataclass(frozen=True)
class DriveLimits:
    """What sarcd trusts of one drive's feedback, and how far its axis may stray from its
    reference (the top-level keys, and each axis's)."""

    counts_per_rev: int = option(16384, unit="counts/rev", ge=4, le=2**24,
                                 doc="the drive's encoder resolution")
    max_velocity: float = option(
        200.0, unit="rad/s", gt=0.0,
        doc="feedback implying a faster motion (its velocity, or its position step since the "
            "last good sample) is implausible: counted, held like a missed one, and "
            "max_missed_feedback in a row trip BadFeedback")
    max_following_error: float = option(
        1.0, unit="rad", gt=0.0,
        doc="|q - qd| beyond this trips FollowingError at once: the axis is not following its "
            "reference (jammed, running away on a reversed encoder, or an offset position the "
            "step test let through); set it to a few times the machine's worst tracking error")


@dataclass(frozen=True)
class AxisConfig(DriveLimits, config.LawConfig):
    """One entry of ``axes:``. A key it does not give takes the top level's value."""

    node_id: int = option(1, ge=0, le=127,
                          doc="the axis's node id, in the range of the link's profile")


# The top-level keys an entry of ``axes:`` inherits when it does not give them.
INHERITED = tuple(f.name for f in fields(AxisConfig) if f.name != "node_id")


@dataclass(frozen=True)
class DaemonConfig(DriveLimits, config.LawConfig):
    bus: config.BusConfig = option(config.BusConfig(), doc="CAN bus")
    loop: config.LoopConfig = option(config.LoopConfig(), doc="control loop timing")
    realtime: RealtimeConfig = option(RealtimeConfig(), doc="scheduling, memory locking")
    link: LinkSpec = option(NATIVE, kinds=KINDS,
                            doc="the drives' profile (kind: native, cia402 or odrive) and its "
                                "parameters")
    keep_seconds: float = option(120.0, unit="s", gt=0.0,
                                 doc="history kept in memory for the summary when not "
                                     "recording to a file (bounded for long runs)")
    axes: tuple[AxisConfig, ...] = option(
        (), doc="several axes on the bus, one entry each (node_id, law, gains, trajectory, "
                "encoder); empty = one axis, node bus.node_id, from the top-level keys")

    @staticmethod
    def expand(data: dict[str, Any], source: str) -> dict[str, Any]:
        """Each ``axes:`` entry over the top-level keys it does not give."""
        return config.expand_axes(data, source, INHERITED)

    def __post_init__(self) -> None:
        nodes = [a.node_id for a in self.axes]
        config.refuse_repeated_nodes(nodes)
        keys = [f"axes[{n}].node_id" for n in range(len(self.axes))] or ["bus.node_id"]
        lo, hi = NODE_RANGE[self.link.kind]
        for key, node in zip(keys, nodes or [self.bus.node_id], strict=True):
            if not lo <= node <= hi:
                raise ConfigError("", key, f"must be at least {lo} and at most {hi} for the "
                                           f"{self.link.kind} profile, got {node}")
            if not TELEMETRY_NODES[0] <= node <= TELEMETRY_NODES[1]:
                raise ConfigError("", key, f"must be at most {TELEMETRY_NODES[1]}: the telemetry "
                                           "frames carry the node in 4 bits in every profile, "
                                           f"got {node}")
        link_ids = {f.can_id for f in link_only_frames(self)}
        clash = sorted(link_ids & {f.can_id for f in own_frames(self)})
        if clash:
            raise ConfigError("", "link", f"the {self.link.kind} frames "
                                          f"{', '.join(f'0x{i:03X}' for i in clash)} collide "
                                          "with sarcd's telemetry frames of the axes in use")


def axes_of(cfg: DaemonConfig) -> tuple[AxisConfig, ...]:
    """The axes the daemon drives: ``axes:``, or the top level as node bus.node_id."""
    if cfg.axes:
        return cfg.axes
    return (AxisConfig(node_id=cfg.bus.node_id, **{k: getattr(cfg, k) for k in INHERITED}),)


def link_only_frames(cfg: DaemonConfig) -> list[FrameSpec]:
    """What the chosen profile's link and drives put on the bus."""
    return list(profile_frames(cfg.link, tuple(a.node_id for a in axes_of(cfg)),
                               cfg.loop.rate_hz, cfg.loop.status_rate_hz))


def own_frames(cfg: DaemonConfig) -> list[FrameSpec]:
    """The daemon's own telemetry frames; ControllerStatus too where the link's own frames do
    not carry it (``SENDS_STATUS``)."""
    return telemetry_frames(native_protocol(), [a.node_id for a in axes_of(cfg)],
                            cfg.loop.status_rate_hz,
                            with_status=not link_class(cfg.link).SENDS_STATUS)


def link_frames(cfg: DaemonConfig) -> list[FrameSpec]:
    """The link's frames and the daemon's own telemetry frames (sent in every profile)."""
    return link_only_frames(cfg) + own_frames(cfg)


def bus_load_pct(cfg: DaemonConfig) -> float:
    """Worst-case share of the bitrate taken by every frame of every axis (control frames per
    cycle, heartbeats at their rates), with the frame lengths the DBC gives."""
    bits = sum(worst_case_bits(f.dlc) * (f.per_cycle * cfg.loop.rate_hz + f.rate_hz)
               for f in link_frames(cfg))
    return 100.0 * bits / (cfg.bus.bitrate or 1_000_000)


def check(cfg: DaemonConfig, source: str) -> None:
    """What the per-key schema cannot see: the rate of every axis against the bitrate, and
    each law's current clamp against what the native CurrentCommand can carry."""
    if cfg.link.kind == NATIVE.kind:
        top = native_protocol()["CurrentCommand"].by_name["Current"].maximum
        for n, a in enumerate(axes_of(cfg)):
            law = config.with_preset(a)
            limit = getattr(law, law.controller).current_limit
            if top is not None and limit > top:
                where = f"axes[{n}]." if cfg.axes else ""
                key = f"{where}{law.controller}.current_limit"
                raise ConfigError(source, key, f"{limit:g} A is beyond the {top:g} A the "
                                               "CurrentCommand frame can carry")
    load = bus_load_pct(cfg)
    if load > cfg.bus.max_load_pct:
        n = len(axes_of(cfg))
        raise ConfigError(source, "loop.rate_hz",
                          f"{n} {'axis' if n == 1 else 'axes'} at {cfg.loop.rate_hz:g} Hz "
                          f"{'needs' if n == 1 else 'need'} up to {load:.0f}% of "
                          f"{cfg.bus.bitrate or 1_000_000} bit/s, "
                          f"above bus.max_load_pct {cfg.bus.max_load_pct:g}%; lower the rate, "
                          "drive fewer axes or raise the bitrate")


# What a reload may change at a cycle boundary: the law's gains and limits. Everything else
# shapes the bus, the schedule or the meaning of the estimates, and needs a restart.
RELOADABLE = ("sarc", "pd")


class ReloadError(ValueError):
    pass


def reload_changes(old: DaemonConfig, new: DaemonConfig) -> list[str]:
    """The reloadable sections that differ; ReloadError names a change that needs a restart."""
    fixed = [f.name for f in fields(DaemonConfig) if f.name not in (*RELOADABLE, "axes") and
             getattr(old, f.name) != getattr(new, f.name)]
    if len(old.axes) != len(new.axes):
        fixed.append("axes")
    if fixed:
        raise ReloadError(f"{', '.join(fixed)} changed; that needs a restart")
    changed = []
    for prefix, a, b in [("", old, new)] + [(f"axes[{n}].", x, y) for n, (x, y) in
                                            enumerate(zip(old.axes, new.axes, strict=True))]:
        moved = [f.name for f in fields(AxisConfig) if hasattr(a, f.name) and
                 f.name not in RELOADABLE and getattr(a, f.name) != getattr(b, f.name)]
        if moved:
            raise ReloadError(f"{prefix}{', '.join(moved)} changed; that needs a restart")
        if a.sarc.initial != b.sarc.initial:
            raise ReloadError(f"{prefix}sarc.initial changed; initial estimates apply only at "
                              "start")
        changed += [prefix + name for name in RELOADABLE if getattr(a, name) != getattr(b, name)]
    return changed
