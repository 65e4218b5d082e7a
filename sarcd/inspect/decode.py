"""A frame explained with the DBC: message, node, signals with units and value-table names.

Frames the DBC does not know, or whose length or values do not match it, are described as such
(with the reason) rather than dropped, so that an inspection shows everything on the wire. Each
drive profile's ID scheme is its own decoder (``sarcd.inspect.profiles``); this is the
``Decoded`` they all give, and the native one.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar
from typing import Protocol as Interface

import can

from sarcd.frames.codec import FrameError, MessageLayout
from sarcd.frames.native import DEFAULT_DBC, Protocol


@dataclass
class Decoded:
    msg: can.Message
    name: str | None = None
    node: int | None = None
    values: dict[str, float] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    labels: dict[str, str] = field(default_factory=dict)
    error: str | None = None  # FrameError kind: unknown_id, wrong_length, out_of_range, ...
    detail: str = ""

    def text(self) -> str:
        where = f"{self.name} node {self.node}" if self.node is not None else f"{self.name}"
        if self.error is not None:
            prefix = f"{where}: " if self.name else ""
            return f"{prefix}<{self.error}> {self.detail}"
        if self.msg.is_remote_frame:
            return f"{where}: request (remote frame, dlc {self.msg.dlc})"
        sigs = []
        for k, v in self.values.items():
            s = f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
            if self.units.get(k):
                s += f" {self.units[k]}"
            if k in self.labels:
                s += f" ({self.labels[k]})"
            sigs.append(s)
        return f"{where}: " + " ".join(sigs) if sigs else where  # SYNC carries nothing

    def as_json(self, line: str) -> dict[str, Any]:
        m = self.msg
        out: dict[str, Any] = {
            "timestamp": m.timestamp, "channel": m.channel, "id": m.arbitration_id,
            "extended": m.is_extended_id, "data": bytes(m.data).hex().upper(),
            "candump": line, "message": self.name, "node": self.node}
        if self.error is not None:
            out["error"], out["detail"] = self.error, self.detail
        elif m.is_remote_frame:
            out["request"] = True
        else:
            out["signals"] = {k: {"value": v, "unit": self.units[k],
                                  **({"label": self.labels[k]} if k in self.labels else {})}
                              for k, v in self.values.items()}
        return out


class Decoder(Interface):
    """A profile's decoding: its DBC's message names (for ``--filter NAME``) and any frame
    explained."""

    DEFAULT_DBC: ClassVar[Path]
    messages: Mapping[str, MessageLayout]

    def __init__(self, dbc_path: str | Path = ...,
                 own_nodes: Collection[int] | None = None) -> None:
        """``own_nodes``: the session's axes, where sarcd's own frames may come from (None:
        any node)."""

    def __call__(self, msg: can.Message) -> Decoded: ...


def not_data(msg: can.Message, remote: bool) -> Decoded | None:
    """What a frame no DBC message describes is (an error frame, a remote request where the
    profile has none, an extended ID: every profile here uses 11-bit IDs), or None."""
    if msg.is_error_frame:
        return Decoded(msg, error="error_frame", detail="CAN error frame")
    if msg.is_remote_frame and not remote:
        return Decoded(msg, error="remote_frame", detail=f"remote request, dlc {msg.dlc}")
    if msg.is_extended_id:
        return Decoded(msg, error="unknown_id",
                       detail=f"extended ID 0x{msg.arbitration_id:08X} is not in the DBC")
    return None


def explained(msg: can.Message, layout: MessageLayout, node: int | None) -> Decoded:
    """A frame of ``layout``'s message decoded: values with their units and value-table
    names, or the reason it does not fit (wrong_length, out_of_range)."""
    try:
        values = layout.decode(bytes(msg.data))
    except FrameError as exc:
        return Decoded(msg, name=layout.name, node=node, error=exc.kind,
                       detail=exc.detail)
    labels = {}
    for s in layout.signals:
        if s.choices and int(values[s.name]) in s.choices:
            labels[s.name] = s.choices[int(values[s.name])]
    return Decoded(msg, layout.name, node, values, {s.name: s.unit for s in layout.signals},
                   labels)


class IdScheme(Interface):
    """What a profile's protocol gives its decoder: its DBC's layouts and an ID's owner."""

    messages: Mapping[str, MessageLayout]

    def identify(self, arbitration_id: int) -> tuple[MessageLayout, int | None]: ...


Explain = Callable[[can.Message, MessageLayout, "int | None"], Decoded]


def decode(scheme: IdScheme, msg: can.Message, remote: bool = False,
           explain: Explain = explained) -> Decoded:
    """A frame in ``scheme``'s IDs (sarcd's native one: function | 4-bit node). ``remote``:
    the frame is a request the profile uses (only its message and node are told)."""
    bad = not_data(msg, remote)
    if bad is not None:
        return bad
    try:
        layout, node = scheme.identify(msg.arbitration_id)
    except FrameError as exc:
        return Decoded(msg, error=exc.kind, detail=exc.detail)
    if msg.is_remote_frame:
        return Decoded(msg, layout.name, node)
    return explain(msg, layout, node)


class NativeDecoder:
    """sarcd's own ID scheme, in which its telemetry is one message among the others: every
    node's is decoded, ``own_nodes`` or not."""

    DEFAULT_DBC = DEFAULT_DBC

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC,
                 own_nodes: Collection[int] | None = None) -> None:
        self.proto = Protocol(dbc_path)
        self.messages = self.proto.messages

    def __call__(self, msg: can.Message) -> Decoded:
        return decode(self.proto, msg)
