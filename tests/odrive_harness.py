"""In-process emulated ODrives: one thread per axis on a python-can virtual bus."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace

import can

from drive_emulator.odrive import ODriveAxis, ODriveConfig, serving


def odrive_config(**kw: object) -> ODriveConfig:
    """The emulator's defaults with ``axis`` fields given by name (``enable_watchdog=True``)
    and the other fields of ODriveConfig as they are."""
    cfg = ODriveConfig()
    axis_fields = {k: v for k, v in kw.items() if hasattr(cfg.axis, k)}
    top = {k: v for k, v in kw.items() if k not in axis_fields}
    return replace(cfg, axis=replace(cfg.axis, **axis_fields), **top)


@contextmanager
def odrives(channel: str, nodes: Sequence[int] = (0,),
            cfg: ODriveConfig | None = None) -> Iterator[dict[int, ODriveAxis]]:
    with serving(lambda: can.Bus(interface="virtual", channel=channel), nodes,
                 cfg or ODriveConfig()) as axes:
        yield axes
