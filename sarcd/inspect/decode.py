"""A frame explained with the DBC: message, node, signals with units and value-table names.

Frames the DBC does not know, or whose length or values do not match it, are described as such
(with the reason) rather than dropped, so that an inspection shows everything on the wire.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import can

from sarcd.frames.native import FrameError, Protocol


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
        if self.error is not None:
            prefix = f"{self.name} node {self.node}: " if self.name else ""
            return f"{prefix}<{self.error}> {self.detail}"
        sigs = []
        for k, v in self.values.items():
            s = f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
            if self.units.get(k):
                s += f" {self.units[k]}"
            if k in self.labels:
                s += f" ({self.labels[k]})"
            sigs.append(s)
        return f"{self.name} node {self.node}: " + " ".join(sigs)

    def as_json(self, line: str) -> dict[str, Any]:
        m = self.msg
        out: dict[str, Any] = {
            "timestamp": m.timestamp, "channel": m.channel, "id": m.arbitration_id,
            "extended": m.is_extended_id, "data": bytes(m.data).hex().upper(),
            "candump": line, "message": self.name, "node": self.node}
        if self.error is not None:
            out["error"], out["detail"] = self.error, self.detail
        else:
            out["signals"] = {k: {"value": v, "unit": self.units.get(k, ""),
                                  **({"label": self.labels[k]} if k in self.labels else {})}
                              for k, v in self.values.items()}
        return out


def decode(proto: Protocol, msg: can.Message) -> Decoded:
    if msg.is_error_frame:
        return Decoded(msg, error="error_frame", detail="CAN error frame")
    if msg.is_remote_frame:
        return Decoded(msg, error="remote_frame", detail=f"remote request, dlc {msg.dlc}")
    if msg.is_extended_id:
        return Decoded(msg, error="unknown_id",
                       detail=f"extended ID 0x{msg.arbitration_id:08X} is not in the DBC")
    try:
        codec, node = proto.identify(msg.arbitration_id)
    except FrameError as exc:
        return Decoded(msg, error=exc.kind, detail=str(exc).split(": ", 1)[1])
    try:
        values = codec.decode(bytes(msg.data))
    except FrameError as exc:
        return Decoded(msg, name=codec.name, node=node, error=exc.kind,
                       detail=str(exc).split(": ", 1)[1])
    labels = {}
    for s in codec.signals:
        if s.choices and int(values[s.name]) in s.choices:
            labels[s.name] = s.choices[int(values[s.name])]
    return Decoded(msg, codec.name, node, values, {s.name: s.unit for s in codec.signals},
                   labels)
