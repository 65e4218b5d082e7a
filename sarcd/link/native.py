"""The ``native`` profile: sarcd's own DBC frames (``dbc/sarcd.dbc``).

Per cycle: one Sync for every node, each drive's DriveFeedback echoing its counter, then each
node's CurrentCommand. The counter echo is how this profile judges freshness; it stays in here.
A drive's fault reaches the daemon from its feedback bits (in the sample) or from its
DriveStatus heartbeat (a LinkError, once the node has been enabled).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can

from sarcd.frames.native import FrameError, Protocol, SignalCodec, native_protocol
from sarcd.frames.states import DriveFault, DriveState
from sarcd.link.base import FrameSpec, Link, LinkError, Sample
from sarcd.plant.encoder import CountUnwrap, position_from_counts

BROADCAST = 0  # the node field of the Sync: every drive answers it
DRIVE_HEARTBEAT_MAX_HZ = 100.0  # the DBC's DriveStatus rate bound, for the bus-load check
Warn = Callable[..., None]


@dataclass(frozen=True)
class NativeLinkConfig:
    """The native profile (dbc/sarcd.dbc) takes everything it needs from the other sections."""


class NativeLink(Link):
    NODES = (0, 15)  # 4 bits of node in every frame ID
    SENDS_STATUS = True

    @classmethod
    def build(cls, params: NativeLinkConfig, bus: can.BusABC | None,
              counts_per_rev: Mapping[int, int], *, period: float, status_rate_hz: float,
              clock: Callable[[], float], warn: Warn) -> NativeLink:
        return cls(bus, counts_per_rev, clock=clock, send_timeout=period,  # type: ignore[arg-type]
                   status_rate_hz=status_rate_hz, warn=warn, proto=native_protocol())

    def __init__(self, bus: can.BusABC, counts_per_rev: Mapping[int, int], *,
                 clock: Callable[[], float], send_timeout: float, status_rate_hz: float,
                 warn: Warn, proto: Protocol | None = None) -> None:
        super().__init__(list(counts_per_rev))
        self.bus, self.clock, self.send_timeout, self.warn = bus, clock, send_timeout, warn
        self.status_rate_hz = status_rate_hz
        self.proto = proto or Protocol()
        self.counts_per_rev = dict(counts_per_rev)
        self._unwrap = {n: CountUnwrap() for n in self.counts_per_rev}  # Position's roll-over
        self._counter = 0  # the last Sync's, echoed by the feedback that answers it
        self._synced = False  # a Sync went out (its counter is then in _counter)
        self._enabled: set[int] = set()  # nodes commanded on since the last disarm
        self._codec = {n: self.proto[n] for n in self.proto.messages}
        self._ids = {name: {n: c.frame_id(n) for n in self.nodes}
                     for name, c in self._codec.items()}
        self._sync_id = self._codec["Sync"].frame_id(BROADCAST)
        for codec in self._codec.values():  # the first call pays for lazy set-up: not in a cycle
            codec.decode(codec.encode({s.name: _in_range(s) for s in codec.signals}))
        # The Sync of each counter value, encoded once: a cycle sends one.
        self._syncs = [can.Message(arbitration_id=self._sync_id, is_extended_id=False,
                                   data=self._codec["Sync"].encode({"Counter": c}))
                       for c in range(256)]

    def frames(self) -> list[FrameSpec]:
        return native_frames(self.proto, self.nodes, self.status_rate_hz)

    # -- frames out -----------------------------------------------------------------------
    def _send(self, can_id: int, name: str, values: Mapping[str, float]) -> None:
        data = self._codec[name].encode(values)
        self._put(can.Message(arbitration_id=can_id, data=data, is_extended_id=False), name)

    def _put(self, msg: can.Message, name: str) -> None:
        try:
            self.bus.send(msg, timeout=self.send_timeout)
        except can.CanError as exc:  # e.g. ENOBUFS: counted and survived
            self.send_errors += 1
            self.warn("send", "send %s failed: %s", name, exc)

    def arm(self, timeout: float) -> None:
        """Enable 0 to every node: output off, and a fault latched earlier cleared. The drives
        need nothing else; the daemon then waits for their first feedback."""
        self.disarm()

    def start_cycle(self, k: int) -> None:
        counter = k & 0xFF
        if self._synced and counter == self._counter:
            # The last Sync's counter again (255 slots skipped after a cycle whose answers
            # were not all read): answers to that one, still queued, would pass for this one's.
            while (msg := self._receive(0.0)) is not None:
                if self._classify(msg) is not None:
                    self.bad_frames["stale_counter"] += 1
        self._counter, self._synced = counter, True
        self._put(self._syncs[counter], "Sync")

    def command(self, node: int, current: float, enable: bool) -> None:
        if enable:
            self._enabled.add(node)
        self._send(self._ids["CurrentCommand"][node], "CurrentCommand",
                   {"Current": current, "Counter": self._counter, "Enable": int(enable)})

    def disarm(self) -> None:
        self._enabled.clear()
        for n in self.nodes:  # one frame is both: zero current, Enable 0
            self._send(self._ids["CurrentCommand"][n], "CurrentCommand",
                       {"Current": 0.0, "Counter": self._counter, "Enable": 0})

    def heartbeat(self, node: int, state: int, fault: int, overruns: int,
                  estimates: Mapping[str, float]) -> None:
        clip = lambda v: max(-32.767, min(32.767, v)) if math.isfinite(v) else 0.0  # noqa: E731
        self._send(self._ids["ControllerStatus"][node], "ControllerStatus", {
            "State": state, "FaultCode": fault, "Overruns": min(overruns, 65535),
            "J_hat": clip(estimates.get("J_hat", 0.0)),
            "tau_st_hat": clip(estimates.get("tau_st_hat", 0.0))})

    # -- frames in ------------------------------------------------------------------------
    def collect(self, deadline: float) -> dict[int, Sample]:
        got: dict[int, Sample] = {}
        while len(got) < len(self.nodes):
            # Past the deadline, still take what has already arrived: if it was this process
            # that was preempted, the drives' answers are waiting in the socket and are valid.
            msg = self._receive(max(0.0, deadline - self.clock()))
            if msg is None:
                break
            t_rx = self.clock()
            fb = self._classify(msg)
            if fb is not None:
                node, values = fb
                got[node] = self._sample(node, values, t_rx)
        return got

    def _receive(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout)
        except (can.CanError, OSError) as exc:  # the interface went down or away
            raise LinkError(None, "BusError", f"receive failed: {exc}") from exc

    def _sample(self, node: int, fb: Mapping[str, Any], t_rx: float) -> Sample:
        fault = None
        if fb["EncoderError"]:  # the more specific of the two bits the drive sets together
            fault = ("EncoderError", "drive reports an encoder error")
        elif fb["Fault"]:
            fault = ("DriveFault", "feedback carries the drive's fault bit")
        count = self._unwrap[node](int(fb["Position"]))
        return Sample(position_from_counts(count, self.counts_per_rev[node]),
                      fb["Velocity"], t_rx, bool(fb["Enabled"]), fault)

    def _classify(self, msg: can.Message) -> tuple[int, dict[str, float]] | None:
        """This cycle's feedback of one of our nodes; counts and ignores everything unusable."""
        if msg.is_error_frame or msg.is_remote_frame:
            self.bad_frames["error_or_remote"] += 1
            return None
        try:
            name, node, values = self.proto.decode(msg.arbitration_id, bytes(msg.data))
        except FrameError as exc:
            self.bad_frames[exc.kind] += 1
            self.warn(exc.kind, "ignored frame 0x%X: %s", msg.arbitration_id, exc)
            return None
        if name == "Sync":  # ours never comes back: another controller is cycling the drives
            raise LinkError(None, "ControllerConflict",
                            f"Sync from another controller (ID 0x{msg.arbitration_id:X})")
        if node not in self.counts_per_rev:
            return None  # another controller's axis on the same bus
        if name == "DriveFeedback":
            if values["Counter"] != self._counter:
                self.bad_frames["stale_counter"] += 1
                return None
            return node, values
        if name == "DriveStatus":
            self.drive_status[node] = values
            if values["State"] == DriveState.Fault and node in self._enabled:
                # Whichever comes first, heartbeat or feedback bit, names the same fault.
                kind = "EncoderError" if values["FaultCode"] == DriveFault.EncoderError else \
                    "DriveFault"
                raise LinkError(node, kind, f"drive reports fault code {values['FaultCode']:.0f}")
            return None
        # CurrentCommand or ControllerStatus with our node id: someone else sent it.
        raise LinkError(node, "ControllerConflict",
                        f"{name} from another controller on node {node}")


def native_frames(proto: Protocol, nodes: Sequence[int], status_rate_hz: float) -> list[FrameSpec]:
    """One Sync per cycle for every node, then per node its command, feedback and heartbeats.
    Our own Sync, CurrentCommand and ControllerStatus are in the receive filters too: sent by
    another controller, they are a conflict, and that must reach us."""
    length = {name: proto[name].length for name in proto.messages}
    out = [FrameSpec(proto["Sync"].frame_id(BROADCAST), length["Sync"], per_cycle=1.0)]
    for n in nodes:
        out += [FrameSpec(proto["CurrentCommand"].frame_id(n), length["CurrentCommand"],
                          per_cycle=1.0),
                FrameSpec(proto["DriveFeedback"].frame_id(n), length["DriveFeedback"],
                          per_cycle=1.0),
                FrameSpec(proto["ControllerStatus"].frame_id(n), length["ControllerStatus"],
                          rate_hz=status_rate_hz),
                FrameSpec(proto["DriveStatus"].frame_id(n), length["DriveStatus"],
                          rate_hz=DRIVE_HEARTBEAT_MAX_HZ)]
    return out


def _in_range(s: SignalCodec) -> float:
    return min(max(0.0, s.minimum if s.minimum is not None else 0.0),
               s.maximum if s.maximum is not None else 0.0)
