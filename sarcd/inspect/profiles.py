"""What sarcdump decodes a bus with: profile kind -> its decoder (each profile's ID scheme over
its DBC). The kinds are sarcd's link profiles (a test holds them equal); a new profile is its
decoder here and one registry line."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import ClassVar
from typing import Protocol as Interface

import can

from sarcd.frames import cia402, odrive
from sarcd.frames.codec import FrameError, MessageLayout
from sarcd.frames.native import STATUS, TELEMETRY, native_protocol
from sarcd.inspect.decode import Decoded, Decoder, NativeDecoder, decode, explained, not_data


class OwnFrames:
    """sarcd's own frames on a drive profile's bus: the telemetry (and the ControllerStatus
    heartbeat) the daemon sends in every profile, in the native ID scheme. Their IDs are also
    valid IDs of the profile (CANopen heartbeats of nodes 16..63, ODrive commands of nodes 56
    and 57), so a frame counts as ours only if it fits the native message whole."""

    NAMES = (STATUS, *TELEMETRY)

    def __init__(self) -> None:
        self.proto = native_protocol()
        self.messages: dict[str, MessageLayout] = {n: self.proto[n] for n in self.NAMES}

    def __call__(self, msg: can.Message) -> Decoded | None:
        d = decode(self.proto, msg)
        return d if d.error is None and d.name in self.messages else None


class IdScheme(Interface):
    """What a profile's protocol gives its decoder: its DBC's layouts and an ID's owner."""

    messages: Mapping[str, MessageLayout]

    def identify(self, arbitration_id: int) -> tuple[MessageLayout, int | None]: ...


class ProfileDecoder:
    """A drive profile's frames in its own ID scheme, with sarcd's telemetry among them."""

    DEFAULT_DBC: ClassVar[Path]
    REMOTE: ClassVar[bool] = False  # whether a remote frame is one of the profile's requests

    def __init__(self, proto: IdScheme) -> None:
        self.own = OwnFrames()
        self.scheme = proto
        self.messages = {**proto.messages, **self.own.messages}

    def __call__(self, msg: can.Message) -> Decoded:
        bad = not_data(msg, remote=self.REMOTE)
        if bad is not None:
            return bad
        ours = self.own(msg)  # never a remote frame: sarcd sends none
        if ours is not None:
            return ours
        try:
            layout, node = self.scheme.identify(msg.arbitration_id)
        except FrameError as exc:
            return Decoded(msg, error=exc.kind, detail=exc.detail)
        if msg.is_remote_frame:
            return Decoded(msg, layout.name, node)
        d = explained(msg, layout, node)
        if d.error is None:
            self.label(d)
        return d

    def label(self, d: Decoded) -> None:
        """Names for values that the DBC's value tables cannot give."""


class Cia402Decoder(ProfileDecoder):
    """CANopen COB-IDs (function code + 7-bit node) over ``dbc/cia402.dbc``."""

    DEFAULT_DBC = cia402.DBC_PATH

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        self.proto = cia402.Cia402Protocol(dbc_path)
        super().__init__(self.proto)

    def label(self, d: Decoded) -> None:
        if "Index" in d.values:  # an SDO's object, as CiA 301 writes it
            d.labels["Index"] = f"0x{int(d.values['Index']):04X}"


class ODriveDecoder(ProfileDecoder):
    """ODrive CAN Simple IDs (node << 5 | command) over ``dbc/odrive-cansimple.dbc``; a remote
    frame is a request (the host's Get_Encoder_Estimates poll), not an error."""

    DEFAULT_DBC = odrive.DBC_PATH
    REMOTE = True
    # Signals whose value table is ODrive.Error's flags: a value is several at once, "A|B".
    FLAGS = ("Axis_Error", "Active_Errors", "Disarm_Reason")

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        self.proto = odrive.ODriveProtocol(dbc_path)
        super().__init__(self.proto)

    def label(self, d: Decoded) -> None:
        for name in self.FLAGS:
            if name in d.values:
                d.labels[name] = self.proto.error_names(int(d.values[name]))


DECODERS: dict[str, type[Decoder]] = {
    "native": NativeDecoder,
    "cia402": Cia402Decoder,
    "odrive": ODriveDecoder,
}
