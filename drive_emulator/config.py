"""emulator.yaml: the simulated drive behind the CAN frames."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

from drive_emulator.bank import NativeDrive
from drive_emulator.faults import FaultConfig
from drive_emulator.profiles import KINDS, PROFILES
from sarcd import config
from sarcd.config import BusConfig
from sarcd.host.rt import RealtimeConfig
from sarcd.link.profiles import NODE_RANGE
from sarcd.plant.plant import PlantParams
from sarcd.schema import ConfigError, Tagged, option


@dataclass(frozen=True)
class DriveParams:
    watchdog_ms: float = option(50.0, unit="ms", gt=0.0, le=10_000.0,
                                doc="no valid CurrentCommand for this long while enabled: "
                                    "output off, fault CommandTimeout (latched)")
    heartbeat_hz: float = option(10.0, unit="Hz", gt=0.0, le=100.0, doc="DriveStatus rate")
    overcurrent: float | None = option(None, unit="A", gt=0.0,
                                       doc="a set-point beyond this trips OverCurrent "
                                           "(latched); null = only clamp to the limit")
    position_offset: int = option(0, unit="counts", ge=-2**31, le=2**31 - 1,
                                  doc="Position at the motor's q = 0 (an absolute multi-turn "
                                      "encoder reads wherever its axis stands); Position rolls "
                                      "over at the INT32 limits, as a drive's register does")


@dataclass(frozen=True)
class DriveSections:
    plant: PlantParams = option(PlantParams(), doc="motor, friction, encoder")
    drive: DriveParams = option(DriveParams(), doc="drive-side safety")
    faults: FaultConfig = option(FaultConfig(), doc="fault injection, all off by default")


@dataclass(frozen=True)
class EmulatedAxis(DriveSections):
    """One entry of ``axes:``: a drive of its own; a section it does not give is the top
    level's (whole sections, not key by key)."""

    node_id: int = option(1, ge=0, le=127, doc="the drive's node id, in the profile's range")


class DriveProfile(Tagged):
    pass


NATIVE = DriveProfile("native", NativeDrive())


def check_nodes(profile: str, nodes: tuple[int, ...], source: str, key: str) -> None:
    """Every node within what the profile can address."""
    lo, hi = NODE_RANGE[profile]
    for n in nodes:
        if not lo <= n <= hi:
            raise ConfigError(source, key, f"node {n} is outside {lo}..{hi}, the {profile} "
                                            "profile's node ids")


INHERITED = tuple(f.name for f in fields(DriveSections))
# The native drive's watchdog, heartbeat and injected faults; a CiA 402 drive has its own
# (profile.sync_timeout_ms, heartbeat_ms), an ODrive its own, and neither injects faults.
NATIVE_SECTIONS = {"drive": DriveParams(), "faults": FaultConfig()}


def refuse_native_sections(profile: str, sections: DriveSections, prefix: str) -> None:
    """A native-only section set in another profile would be silently ignored: refused."""
    for name, default in NATIVE_SECTIONS.items():
        if getattr(sections, name) != default:
            raise ConfigError("", f"{prefix}{name}", f"the {profile} profile does not use the "
                                                     f"native drive's {name}: section (its "
                                                     "drive's own parameters are under profile:)")


@dataclass(frozen=True)
class EmulatorConfig(DriveSections):
    bus: BusConfig = option(BusConfig(), doc="CAN bus")
    realtime: RealtimeConfig = option(RealtimeConfig(), doc="scheduling, memory locking")
    profile: DriveProfile = option(NATIVE, kinds=KINDS,
                                   doc=f"what the drives speak (kind: {', '.join(KINDS)}) "
                                       "and that drive's own parameters")
    axes: tuple[EmulatedAxis, ...] = option(
        (), doc="several drives in one process, one entry each (node_id, plant, drive, faults); "
                "empty = one drive, node bus.node_id, from the top-level sections")

    @staticmethod
    def expand(data: dict[str, Any], source: str) -> dict[str, Any]:
        return config.expand_axes(data, source, INHERITED)

    def __post_init__(self) -> None:
        # Each drive's plant is the top-level (or its axes: entry's) plant: one that a
        # profile's own schema carries (the ODrive's) would be silently ignored.
        if getattr(self.profile.params, "plant", PlantParams()) != PlantParams():
            raise ConfigError("", "profile.plant", "the plant is the top-level plant: section")
        if not PROFILES[self.profile.kind].native_sections:
            refuse_native_sections(self.profile.kind, self, "")
            for n, a in enumerate(self.axes):
                refuse_native_sections(self.profile.kind, a, f"axes[{n}].")
        if self.axes:
            # drives_of() would keep one of them: refused, as sarcd refuses it.
            config.refuse_repeated_nodes([a.node_id for a in self.axes])
            for n, a in enumerate(self.axes):
                check_nodes(self.profile.kind, (a.node_id,), "", f"axes[{n}].node_id")
        else:
            check_nodes(self.profile.kind, (self.bus.node_id,), "", "bus.node_id")


def drives_of(cfg: EmulatorConfig, nodes: tuple[int, ...] | None = None) -> list[EmulatorConfig]:
    """One single-drive configuration per emulated node: ``nodes`` (each from its ``axes:``
    entry if there is one, else the top level), or every ``axes:`` entry, or bus.node_id."""
    entries = {a.node_id: a for a in cfg.axes}
    if nodes is None:
        nodes = tuple(entries) or (cfg.bus.node_id,)
    out = []
    for n in nodes:
        src = entries.get(n, cfg)
        out.append(replace(cfg, bus=replace(cfg.bus, node_id=n), axes=(),
                           **{k: getattr(src, k) for k in INHERITED}))
    return out
