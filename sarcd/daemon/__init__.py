"""The daemon: the cycle on absolute deadlines, one Axis per node, safety and reload."""

from sarcd.daemon.core import (
    FAULT,
    RUNNING,
    STATE_NAMES,
    Daemon,
    DaemonConfig,
    StartupError,
    bus_load_pct,
    check,
)

__all__ = ["FAULT", "RUNNING", "STATE_NAMES", "Daemon", "DaemonConfig", "StartupError",
           "bus_load_pct", "check"]
