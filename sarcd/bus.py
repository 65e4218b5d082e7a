"""Opening a python-can bus from the configuration, with errors a user can act on."""

from __future__ import annotations

import errno

import can

from sarcd.config import BusConfig

# Interfaces whose bitrate is a property of the link, set outside the process (ip link).
LINK_CONFIGURED = {"socketcan", "virtual", "udp_multicast"}


class BusOpenError(RuntimeError):
    pass


def open_bus(cfg: BusConfig) -> can.BusABC:
    kwargs = {}
    if cfg.bitrate is not None and cfg.interface not in LINK_CONFIGURED:
        kwargs["bitrate"] = cfg.bitrate
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
    except OSError as exc:
        hint = ""
        if exc.errno == errno.EAFNOSUPPORT:
            hint = " (this kernel has no CAN support; see README 'Real SocketCAN')"
        elif exc.errno in (errno.ENODEV, errno.ENXIO):
            hint = (f" (no such interface; create it, e.g. 'ip link add dev {cfg.channel} "
                    "type vcan')")
        raise BusOpenError(f"cannot open {cfg.interface} bus {cfg.channel!r}: "
                           f"{exc.strerror or exc}{hint}") from exc
    except (can.CanError, ValueError, ImportError, NotImplementedError) as exc:
        raise BusOpenError(f"cannot open {cfg.interface} bus {cfg.channel!r}: {exc}") from exc
