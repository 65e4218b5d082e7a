"""The drive profiles sarcd speaks, chosen by sarcd.yaml's ``link:`` section: one registry
line each, from which the schema takes its kinds, the config check its node-id range, and the
daemon its link."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping

import can

from sarcd.link.base import FrameSpec, Link, plain_warn
from sarcd.link.cia402 import Cia402Link, Cia402LinkConfig
from sarcd.link.native import NativeLink, NativeLinkConfig
from sarcd.link.odrive import ODriveLink, ODriveLinkConfig
from sarcd.schema import Tagged


class LinkSpec(Tagged):
    pass


# The profile registry: kind -> (its link: section's parameters, its link). A new profile is
# one module in sarcd/link/ plus one line here.
PROFILES: dict[str, tuple[type, type[Link]]] = {
    "native": (NativeLinkConfig, NativeLink),
    "cia402": (Cia402LinkConfig, Cia402Link),
    "odrive": (ODriveLinkConfig, ODriveLink),
}
KINDS: dict[str, type] = {kind: params for kind, (params, _) in PROFILES.items()}
NODE_RANGE: dict[str, tuple[int, int]] = {kind: link.NODES
                                          for kind, (_, link) in PROFILES.items()}
NATIVE = LinkSpec("native", NativeLinkConfig())


def link_class(spec: LinkSpec) -> type[Link]:
    return PROFILES[spec.kind][1]


def make_link(spec: LinkSpec, bus: can.BusABC | None, counts_per_rev: Mapping[int, int],
              period: float, status_rate_hz: float, *,
              clock: Callable[[], float], warn: Callable[..., None] = plain_warn) -> Link:
    """The chosen profile's link for these nodes (``counts_per_rev`` by node); see
    ``Link.build``."""
    return link_class(spec).build(spec.params, bus, counts_per_rev, period=period,
                                  status_rate_hz=status_rate_hz, clock=clock, warn=warn)


@functools.lru_cache(maxsize=64)
def profile_frames(spec: LinkSpec, nodes: tuple[int, ...], rate_hz: float,
                   status_rate_hz: float) -> tuple[FrameSpec, ...]:
    """What the chosen link and its drives put on the bus at ``rate_hz``. Cached: building a
    CiA 402 link reads the EDS, and every DaemonConfig checks its IDs."""
    # At 0 Hz no cycle runs: what is left on the bus is the heartbeats (a bus-load baseline).
    period = 1.0 / rate_hz if rate_hz > 0.0 else math.inf
    link = make_link(spec, None, dict.fromkeys(nodes, 1), period, status_rate_hz,
                     clock=lambda: 0.0)
    return tuple(link.frames())
