"""emulator.yaml: the simulated drive behind the CAN frames."""

from __future__ import annotations

from dataclasses import dataclass

from drive_emulator.faults import FaultConfig
from sarcd.config import BusConfig
from sarcd.plant.plant import PlantParams
from sarcd.rt import RealtimeConfig
from sarcd.schema import option


@dataclass(frozen=True)
class DriveParams:
    watchdog_ms: float = option(50.0, unit="ms", gt=0.0, le=10_000.0,
                                doc="no valid CurrentCommand for this long while enabled: "
                                    "output off, fault CommandTimeout (latched)")
    heartbeat_hz: float = option(10.0, unit="Hz", gt=0.0, le=100.0, doc="DriveStatus rate")
    overcurrent: float | None = option(None, unit="A", gt=0.0,
                                       doc="a set-point beyond this trips OverCurrent "
                                           "(latched); null = only clamp to the limit")


@dataclass(frozen=True)
class EmulatorConfig:
    bus: BusConfig = option(BusConfig(), doc="CAN bus")
    plant: PlantParams = option(PlantParams(), doc="motor, friction, encoder")
    drive: DriveParams = option(DriveParams(), doc="drive-side safety")
    realtime: RealtimeConfig = option(RealtimeConfig(), doc="scheduling, memory locking")
    faults: FaultConfig = option(FaultConfig(), doc="fault injection, all off by default")
