"""The drive profiles sarcd speaks, chosen by sarcd.yaml's ``link:`` section: each one's
parameters, its node-id range, and the link the daemon builds for it."""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import can

from sarcd.frames.native import Protocol
from sarcd.link.base import FrameSpec, Link
from sarcd.link.cia402 import Cia402Link, Cia402LinkConfig
from sarcd.link.native import NativeLink, native_frames
from sarcd.link.odrive import ODriveLink, ODriveLinkConfig
from sarcd.schema import Tagged


@dataclass(frozen=True)
class NativeLinkConfig:
    """The native profile (dbc/sarcd.dbc) takes everything it needs from the other sections."""


class LinkSpec(Tagged):
    pass


KINDS: dict[str, type] = {"native": NativeLinkConfig, "cia402": Cia402LinkConfig,
                          "odrive": ODriveLinkConfig}
NATIVE = LinkSpec("native", NativeLinkConfig())

# The node ids each profile can address: native 4 bits in every frame ID, CANopen 1..127,
# ODrive's 6-bit node field.
NODE_RANGE = {"native": (0, 15), "cia402": (1, 127), "odrive": (0, 63)}


def make_link(spec: LinkSpec, bus: can.BusABC | None, counts_per_rev: Mapping[int, int],
              period: float, status_rate_hz: float, *,
              clock: Callable[[], float], warn: Callable[..., None] | None = None) -> Link:
    """The chosen profile's link for these nodes (``counts_per_rev`` by node). A link built
    on no bus only answers ``frames()``: the receive filters are needed before the bus opens."""
    nodes = list(counts_per_rev)
    if spec.kind == "cia402":
        return Cia402Link(bus, nodes, period, spec.params, clock=clock)  # type: ignore[arg-type]
    if spec.kind == "odrive":
        return ODriveLink(bus, nodes, spec.params, clock=clock,  # type: ignore[arg-type]
                          counts_per_rev=counts_per_rev)
    return NativeLink(bus, dict(counts_per_rev), clock=clock, send_timeout=period,
                      status_rate_hz=status_rate_hz, warn=warn)  # type: ignore[arg-type]


def profile_frames(spec: LinkSpec, nodes: list[int], rate_hz: float, status_rate_hz: float,
                   proto: Protocol | None = None) -> list[FrameSpec]:
    """What the chosen link and its drives put on the bus at ``rate_hz``."""
    if spec.kind == "native":
        return native_frames(proto or Protocol(), nodes, status_rate_hz)
    return list(_link_frames(spec, tuple(nodes), rate_hz, status_rate_hz))


@functools.lru_cache(maxsize=64)
def _link_frames(spec: LinkSpec, nodes: tuple[int, ...], rate_hz: float,
                 status_rate_hz: float) -> tuple[FrameSpec, ...]:
    # Cached: building a CiA 402 link reads the EDS, and every DaemonConfig checks its IDs.
    link = make_link(spec, None, dict.fromkeys(nodes, 1), 1.0 / rate_hz, status_rate_hz,
                     clock=lambda: 0.0)
    return tuple(link.frames())
