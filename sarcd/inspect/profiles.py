"""What sarcdump decodes a bus with: profile kind -> its decoder (each profile's ID scheme over
its DBC). The kinds are sarcd's link profiles (a test holds them equal); a new profile is its
decoder here and one registry line."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Collection
from pathlib import Path
from typing import ClassVar

import can

from sarcd.frames import cia402, odrive
from sarcd.frames.codec import MessageLayout
from sarcd.frames.native import STATUS, TELEMETRY, native_protocol
from sarcd.inspect.decode import Decoded, Decoder, IdScheme, NativeDecoder, decode, explained


class OwnFrames:
    """sarcd's own frames on a drive profile's bus: the telemetry (and the ControllerStatus
    heartbeat) the daemon sends in every profile, in the native ID scheme. Their IDs are also
    valid IDs of the profile (CANopen heartbeats of nodes 16..63, ODrive nodes 56 and 57), so
    a frame counts as ours only if it fits the native message whole, and, given the nodes of
    the session's axes (``--config``), only on those. The fit tells a 1-byte CANopen heartbeat
    from an 8-byte ControllerStatus; an ODrive of node 56 or 57 on a bus sarcdump knows no
    axes of is taken for sarcd's."""

    NAMES = (STATUS, *TELEMETRY)

    def __init__(self, nodes: Collection[int] | None = None) -> None:
        self.proto = native_protocol()
        self.messages: dict[str, MessageLayout] = {n: self.proto[n] for n in self.NAMES}
        self.nodes = None if nodes is None else frozenset(nodes)

    def __call__(self, msg: can.Message) -> Decoded | None:
        d = decode(self.proto, msg)
        if d.error is not None or d.name not in self.messages:
            return None
        return d if self.nodes is None or d.node in self.nodes else None


class ProfileDecoder(ABC):
    """A drive profile's frames in its own ID scheme, with sarcd's telemetry among them."""

    DEFAULT_DBC: ClassVar[Path]

    def __init__(self, proto: IdScheme, own_nodes: Collection[int] | None) -> None:
        self.own = OwnFrames(own_nodes)
        self.proto = proto
        self.messages = {**proto.messages, **self.own.messages}

    def __call__(self, msg: can.Message) -> Decoded:
        ours = self.own(msg)  # never a remote frame: sarcd sends none
        if ours is not None:
            return ours
        return decode(self.proto, msg, msg.is_remote_frame and self.is_request(msg),
                      self.explain)

    @abstractmethod
    def is_request(self, msg: can.Message) -> bool:
        """Whether a remote frame is one the profile uses (else it is shown as an error)."""

    def explain(self, msg: can.Message, layout: MessageLayout, node: int | None) -> Decoded:
        return explained(msg, layout, node)


class Cia402Decoder(ProfileDecoder):
    """CANopen COB-IDs (function code + 7-bit node) over ``dbc/cia402.dbc``; a remote frame
    at a node's heartbeat COB-ID is node guarding's request."""

    DEFAULT_DBC = cia402.DBC_PATH

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC,
                 own_nodes: Collection[int] | None = None) -> None:
        super().__init__(cia402.Cia402Protocol(dbc_path), own_nodes)

    def is_request(self, msg: can.Message) -> bool:
        cob = msg.arbitration_id
        return cob & ~cia402.NODE_MASK == cia402.HEARTBEAT and cob & cia402.NODE_MASK != 0

    def explain(self, msg: can.Message, layout: MessageLayout, node: int | None) -> Decoded:
        if layout.name == "SYNC" and len(msg.data) == 1:
            # A SYNC producer with a counter (0x1019 set) adds one byte, 1..the overflow.
            return Decoded(msg, layout.name, None, {"SyncCounter": msg.data[0]},
                           {"SyncCounter": ""})
        d = super().explain(msg, layout, node)
        if d.error is None and "Index" in d.values:  # an SDO's object, as CiA 301 writes it
            d.labels["Index"] = f"0x{int(d.values['Index']):04X}"
        return d


class ODriveDecoder(ProfileDecoder):
    """ODrive CAN Simple IDs (node << 5 | command) over ``dbc/odrive-cansimple.dbc``; a remote
    frame is a request (the host's Get_Encoder_Estimates poll), not an error."""

    DEFAULT_DBC = odrive.DBC_PATH
    proto: odrive.ODriveProtocol
    # Signals whose value table is ODrive.Error's flags: a value is several at once, "A|B".
    FLAGS = ("Axis_Error", "Active_Errors", "Disarm_Reason")

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC,
                 own_nodes: Collection[int] | None = None) -> None:
        proto = odrive.ODriveProtocol(dbc_path)
        try:
            proto.error_table  # noqa: B018 (read once here: a DBC without it is refused)
        except KeyError as exc:
            raise ValueError(f"{exc.args[0]}, which names the error flags") from exc
        super().__init__(proto, own_nodes)

    def is_request(self, msg: can.Message) -> bool:
        return True

    def explain(self, msg: can.Message, layout: MessageLayout, node: int | None) -> Decoded:
        d = super().explain(msg, layout, node)
        for name in self.FLAGS:
            if d.error is None and name in d.values:
                d.labels[name] = self.proto.error_names(int(d.values[name]))
        return d


DECODERS: dict[str, type[Decoder]] = {
    "native": NativeDecoder,
    "cia402": Cia402Decoder,
    "odrive": ODriveDecoder,
}
