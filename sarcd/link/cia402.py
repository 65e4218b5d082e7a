"""The `cia402` profile: sarcd as the CANopen master of CiA 402 drives in cyclic synchronous
torque (mode 10).

Bring-up (``arm``) uses python-canopen's NMT master and SDO client, with a receive thread that
lives only as long as the bring-up; every refusal raises LinkError naming the node, the object
and the SDO abort code. The cycle is ours, on the daemon's thread: SYNC, then TPDO1 (statusword,
position) and TPDO2 (velocity, torque) of every node, then RPDO1 (controlword, target torque),
which the drive applies at the next SYNC. The PDO layouts are the ones ``arm`` writes, encoded by
``pdo_codec`` (proved byte-identical to python-canopen's PDO encoding).

On a bus that hands a sender its own frames back (udp_multicast), the bus must come from
``sarcd.host.bus.open_bus``, whose DropOwnEchoes removes them: our own SYNC or RPDO would otherwise
be taken for another master's (ControllerConflict).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import can
import canopen
from canopen.emcy import EmcyError
from canopen.nmt import NmtError
from canopen.sdo import SdoAbortedError, SdoCommunicationError, SdoVariable

from sarcd.frames.codec import DBC_DIR
from sarcd.link.base import FrameSpec, Link, LinkError, Sample
from sarcd.link.cia402_units import Unit, UnitError, position_unit, velocity_unit
from sarcd.link.pdo_codec import PdoCodec, entries_from_od
from sarcd.plant.encoder import CountUnwrap, position_from_counts
from sarcd.schema import option

log = logging.getLogger("sarcd.cia402")

DEFAULT_EDS = DBC_DIR / "cia402.eds"

DEVICE_PROFILE_402 = 402
CST = 10
SYNC_COB = 0x080
PDO_INVALID = 0x80000000
CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_SHUTDOWN = 0x00, 0x02, 0x06
CW_SWITCH_ON, CW_ENABLE_OPERATION, CW_FAULT_RESET = 0x07, 0x0F, 0x80
STOP_CONTROLWORD = {"quick_stop": CW_QUICK_STOP, "disable_operation": CW_SWITCH_ON}

# (mask, value) of the statusword for the states the bring-up walks through (CiA 402).
SW_STATES = {
    "NOT READY TO SWITCH ON": (0x4F, 0x00), "SWITCH ON DISABLED": (0x4F, 0x40),
    "READY TO SWITCH ON": (0x6F, 0x21), "SWITCHED ON": (0x6F, 0x23),
    "OPERATION ENABLED": (0x6F, 0x27), "QUICK STOP ACTIVE": (0x6F, 0x07),
    "FAULT REACTION ACTIVE": (0x4F, 0x0F), "FAULT": (0x4F, 0x08),
}
SW_FAULT = 0x0008
# CSx modes: statusword bit 12 set when the drive follows the target value; clear, it ignores
# it (not synchronised, another mode) and OPERATION ENABLED alone puts no torque under our law.
SW_FOLLOWING = 0x1000
ERROR_REGISTER_GENERIC = 0x01  # 0x1001 bit 0: set while any error stands (CiA 301)
# SDO aborts that say an object or sub-index is not in the drive's dictionary (CiA 301).
ABORT_NO_OBJECT, ABORT_NO_SUBINDEX = 0x06020000, 0x06090011
NMT_NAMES = {0x00: "boot-up", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}

# The mapping this link writes: RPDO1, TPDO1, TPDO2 (the EDS defaults of the emulated drive).
RPDO1 = (0x60400010, 0x60710010)  # controlword, target torque
TPDO1 = (0x60410010, 0x60640020)  # statusword, position actual
TPDO2 = (0x606C0020, 0x60770010)  # velocity actual, torque actual


@dataclass(frozen=True)
class Cia402LinkConfig:
    torque_constant: float = option(0.1, unit="Nm/A", gt=0.0,
                                    doc="motor torque constant: the law's current times this "
                                        "is the torque sent in thousandths of 0x6076")
    counts_per_rev: int | None = option(None, unit="counts/rev", ge=4, le=2**31,
                                        doc="position increments per revolution; null = read "
                                            "0x608F (encoder increments / motor revolutions)")
    units: str = option("drive", choices=("drive", "increments"),
                        doc="drive: read SI unit position and velocity (0x60A8, 0x60A9) and "
                            "convert from them, increments where the drive has neither; "
                            "increments: take 0x6064 and 0x606C as increments and "
                            "increments/s without reading them")
    master_id: int = option(127, ge=1, le=127,
                            doc="sarcd's node id: its heartbeat is 0x700 + this")
    heartbeat_ms: int = option(100, unit="ms", ge=1, le=65535, doc="sarcd's heartbeat period")
    consumer_ms: int = option(300, unit="ms", ge=0, le=65535,
                              doc="each drive faults when sarcd's heartbeat is silent this long "
                                  "(0x1016); 0 = no monitoring")
    drive_heartbeat_ms: int = option(100, unit="ms", ge=0, le=65535,
                                     doc="each drive's heartbeat period (0x1017)")
    stop: str = option("quick_stop", choices=("quick_stop", "disable_operation"),
                       doc="controlword after the zero torque at every stop and fault")
    sdo_timeout: float = option(0.3, unit="s", gt=0.0, le=10.0, doc="SDO response timeout")
    state_timeout: float = option(0.5, unit="s", gt=0.0, le=10.0,
                                  doc="time each bring-up step (mode, power state) may take")


def state_name(sw: int) -> str:
    for name, (mask, value) in SW_STATES.items():
        if sw & mask == value:
            return name
    return "UNKNOWN"


def interpolation_period(period_s: float) -> tuple[int, int]:
    """0x60C2 as (mantissa 1..255, exponent): the coarsest exact decimal form of the period."""
    for exponent in range(-1, -7, -1):
        mantissa = period_s / 10.0 ** exponent
        if mantissa >= 1.0 and abs(mantissa - round(mantissa)) < 1e-6 and round(mantissa) <= 255:
            return round(mantissa), exponent
    raise ValueError(f"period {period_s} s has no 0x60C2 form")


def emcy_text(code: int) -> str:
    desc = EmcyError(code, 0, b"", 0.0).get_desc()
    return f"EMCY 0x{code:04X}" + (f" ({desc})" if desc else "")


@dataclass
class _Node:
    remote: canopen.RemoteNode
    counts_per_rev: int = 0
    position_unit: Unit | None = None  # None: 0x6064 in increments (no 0x60A8)
    velocity_unit: Unit | None = None  # None: 0x606C in increments/s (no 0x60A9)
    rated_torque: float = 0.0  # Nm
    tpdo1: tuple[int, int] | None = None  # this cycle's (statusword, position)
    unwrap: CountUnwrap = field(default_factory=CountUnwrap)  # 0x6064 across its roll-over
    tpdo2: tuple[int, int] | None = None  # (velocity, torque)
    t_rx: float = 0.0
    emcy: int = 0  # the last EMCY's code until an error reset
    controlword: int = CW_ENABLE_OPERATION


class Cia402Link(Link):
    NODES = (1, 127)  # CANopen node ids

    @classmethod
    def build(cls, params: Cia402LinkConfig, bus: can.BusABC | None,
              counts_per_rev: Mapping[int, int], *, period: float, status_rate_hz: float,
              clock: Callable[[], float], warn: Callable[..., None]) -> Cia402Link:
        return cls(bus, list(counts_per_rev), period, params, clock=clock)  # type: ignore[arg-type]

    def __init__(self, bus: can.BusABC, nodes: Sequence[int], period: float,
                 cfg: Cia402LinkConfig | None = None, eds: Path = DEFAULT_EDS,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(nodes)
        self.bus, self.period, self.cfg, self.clock = bus, period, cfg or Cia402LinkConfig(), clock
        self.network = canopen.Network(bus)
        self.n: dict[int, _Node] = {}
        for nid in self.nodes:
            remote = canopen.RemoteNode(nid, canopen.import_od(str(eds), nid))
            remote.sdo.RESPONSE_TIMEOUT = self.cfg.sdo_timeout
            self.network.add_node(remote)
            self.n[nid] = _Node(remote)
        od = self.n[self.nodes[0]].remote.object_dictionary
        self._rpdo = PdoCodec(entries_from_od(od, RPDO1, receive=True))
        self._tpdo1 = PdoCodec(entries_from_od(od, TPDO1, receive=False))
        self._tpdo2 = PdoCodec(entries_from_od(od, TPDO2, receive=False))
        self._by_id: dict[int, tuple[int, str]] = {}
        for nid in self.nodes:
            self._by_id |= {0x180 + nid: (nid, "tpdo1"), 0x280 + nid: (nid, "tpdo2"),
                            0x080 + nid: (nid, "emcy"), 0x700 + nid: (nid, "heartbeat"),
                            0x200 + nid: (nid, "rpdo"), 0x580 + nid: (nid, "sdo")}
        self._heartbeat = bytes([0x05])
        self._t_heartbeat = -1e9
        self.identity: dict[int, tuple[int, int]] = {}  # node -> (vendor id, product code)

    # -- what goes on the bus -------------------------------------------------------------
    def frames(self) -> list[FrameSpec]:
        hb = self.cfg.drive_heartbeat_ms
        specs = [FrameSpec(SYNC_COB, 0, per_cycle=1.0),
                 FrameSpec(0x700 + self.cfg.master_id, 1,
                           rate_hz=1000.0 / self.cfg.heartbeat_ms, rx=False)]
        for nid in self.nodes:
            specs += [FrameSpec(0x200 + nid, self._rpdo.size, per_cycle=1.0),
                      FrameSpec(0x180 + nid, self._tpdo1.size, per_cycle=1.0),
                      FrameSpec(0x280 + nid, self._tpdo2.size, per_cycle=1.0),
                      FrameSpec(0x080 + nid, 8),
                      FrameSpec(0x580 + nid, 8),
                      FrameSpec(0x700 + nid, 1, rate_hz=1000.0 / hb if hb else 0.0)]
        return specs

    def _send(self, cob_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        except can.CanError as exc:
            self.send_errors += 1
            log.debug("send failed: %s", exc)

    def _send_heartbeat(self, now: float) -> None:
        if now - self._t_heartbeat >= self.cfg.heartbeat_ms * 1e-3:
            self._t_heartbeat = now
            self._send(0x700 + self.cfg.master_id, self._heartbeat)

    # -- bring-up -------------------------------------------------------------------------
    def arm(self, timeout: float) -> None:
        stop = threading.Event()
        pump = threading.Thread(target=self._pump, args=(stop,), name="cia402-bring-up",
                                daemon=True)
        pump.start()
        try:
            for nid in self.nodes:
                self._bring_up(nid, timeout)
        finally:
            stop.set()
            pump.join()

    def _pump(self, stop: threading.Event) -> None:
        """Bring-up only: hand every frame to python-canopen and keep our heartbeat going."""
        while not stop.is_set():
            self._send_heartbeat(self.clock())
            try:
                msg = self.bus.recv(timeout=0.01)
            except can.CanError as exc:
                log.warning("receive failed during bring-up: %s", exc)
                continue
            if msg is not None and not msg.is_error_frame:
                self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def _sdo_error(self, nid: int, what: str, exc: Exception) -> LinkError:
        if isinstance(exc, SdoAbortedError):
            return LinkError(nid, "SdoAbort", f"{what}: abort 0x{exc.code:08X} ({exc})")
        if isinstance(exc, can.CanError):  # python-canopen gives up on a failed send
            return LinkError(nid, "BusError", f"{what}: {exc}")
        return LinkError(nid, "SdoTimeout", f"{what}: {exc}")

    def _entry(self, nid: int, index: int, sub: int) -> SdoVariable:
        # Sub-index 0 of a record or an array is an entry of its own: ``.raw`` set on the
        # record itself would be a Python attribute, and no SDO transfer at all.
        obj = self.n[nid].remote.sdo[index]
        return obj if isinstance(obj, SdoVariable) else obj[sub]

    def _read(self, nid: int, index: int, sub: int = 0) -> int:
        try:
            return self._entry(nid, index, sub).raw
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            raise self._sdo_error(nid, f"read 0x{index:04X}:{sub:02X}", exc) from None

    def _write(self, nid: int, index: int, sub: int, value: int) -> None:
        try:
            self._entry(nid, index, sub).raw = value
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            raise self._sdo_error(nid, f"write 0x{index:04X}:{sub:02X} = 0x{value:X}",
                                  exc) from None

    def _wait_alive(self, nid: int, timeout: float) -> None:
        nmt = self.n[nid].remote.nmt
        try:
            nmt.wait_for_heartbeat(timeout / 2)
            return
        except NmtError:
            pass
        log.info("node %d: no heartbeat; NMT reset communication", nid)
        nmt.state = "RESET COMMUNICATION"
        try:
            nmt.wait_for_bootup(timeout / 2)
        except NmtError:
            raise LinkError(nid, "NoBootUp", f"no heartbeat or boot-up in {timeout:g} s "
                                             "(NMT reset communication sent)") from None

    def _bring_up(self, nid: int, timeout: float) -> None:
        node = self.n[nid]
        self._wait_alive(nid, timeout)
        if node.remote.nmt.state != "PRE-OPERATIONAL":
            node.remote.nmt.state = "PRE-OPERATIONAL"
        device = self._read(nid, 0x1000)
        if device & 0xFFFF != DEVICE_PROFILE_402:
            raise LinkError(nid, "WrongDevice", f"0x1000 device type 0x{device:08X}: profile "
                                                f"{device & 0xFFFF}, not 402")
        self.identity[nid] = (self._read(nid, 0x1018, 1), self._read(nid, 0x1018, 2))
        node.rated_torque = self._read(nid, 0x6076) * 1e-3
        if node.rated_torque <= 0.0:
            raise LinkError(nid, "BadParameter", "0x6076 rated torque is 0")
        if self.cfg.counts_per_rev:
            node.counts_per_rev = self.cfg.counts_per_rev
        else:
            increments, revolutions = self._read(nid, 0x608F, 1), self._read(nid, 0x608F, 2)
            if revolutions < 1 or increments < revolutions or increments % revolutions:
                raise LinkError(nid, "BadParameter", f"0x608F position encoder resolution is "
                                f"{increments} increments per {revolutions} revolutions, not a "
                                "whole number of counts per revolution; set "
                                "link.counts_per_rev")
            node.counts_per_rev = increments // revolutions
        if self.cfg.units == "drive":
            node.position_unit = self._unit(nid, 0x60A8, position_unit)
            node.velocity_unit = self._unit(nid, 0x60A9, velocity_unit)
            self._check_factor_group(nid, node)
        for com, mapping, cob, words in ((0x1400, 0x1600, 0x200 + nid, RPDO1),
                                         (0x1800, 0x1A00, 0x180 + nid, TPDO1),
                                         (0x1801, 0x1A01, 0x280 + nid, TPDO2)):
            self._write(nid, com, 1, cob | PDO_INVALID)
            self._write(nid, com, 2, 1)  # synchronous, every SYNC
            self._write(nid, mapping, 0, 0)
            for sub, word in enumerate(words, start=1):
                self._write(nid, mapping, sub, word)
            self._write(nid, mapping, 0, len(words))
            self._write(nid, com, 1, cob)
        self._write(nid, 0x6060, 0, CST)
        mode = self._poll(lambda: self._read(nid, 0x6061), lambda m: m == CST)
        if mode != CST:
            raise LinkError(nid, "ModeRefused", f"0x6061 modes of operation display is {mode} "
                                                f"after 0x6060 = {CST}")
        self._write(nid, 0x1006, 0, round(self.period * 1e6))
        mantissa, exponent = interpolation_period(self.period)
        self._write(nid, 0x60C2, 1, mantissa)
        self._write(nid, 0x60C2, 2, exponent)
        self._write(nid, 0x1016, 1, self.cfg.master_id << 16 | self.cfg.consumer_ms)
        self._write(nid, 0x1017, 0, self.cfg.drive_heartbeat_ms)
        self._t_heartbeat = -1e9  # the drive's consumer arms on our next heartbeat: send it now
        node.remote.nmt.state = "OPERATIONAL"
        state = state_name(self._read(nid, 0x6041))
        if state in ("FAULT", "FAULT REACTION ACTIVE"):
            if state != "FAULT":  # a reset's rising edge counts in FAULT only: let it end
                self._poll(lambda: self._read(nid, 0x6041), lambda v: state_name(v) == "FAULT")
            self._step(nid, CW_DISABLE_VOLTAGE, None)
            self._step(nid, CW_FAULT_RESET, "SWITCH ON DISABLED")
        elif state == "QUICK STOP ACTIVE":
            # Where the last run's quick stop left a drive whose 0x605A keeps it there: only
            # Disable voltage leaves it (transition 12), and Shutdown would be refused.
            self._step(nid, CW_DISABLE_VOLTAGE, "SWITCH ON DISABLED")
        self._write(nid, 0x6071, 0, 0)
        for cw, state in ((CW_SHUTDOWN, "READY TO SWITCH ON"), (CW_SWITCH_ON, "SWITCHED ON"),
                          (CW_ENABLE_OPERATION, "OPERATION ENABLED")):
            self._step(nid, cw, state)
        node.controlword = CW_ENABLE_OPERATION
        log.info("node %d: operation enabled in CST (vendor 0x%08X product 0x%08X)", nid,
                 *self.identity[nid])

    def _check_factor_group(self, nid: int, node: _Node) -> None:
        """The gear ratio (0x6091) and the feed constant (0x6092), where the drive has them.
        The law acts on the motor shaft in the units read above; a gear or a feed would scale
        position and velocity alike, by a factor no check of one against the other can see,
        and the law's gains with it. So: a 1:1 gear, and a feed of one revolution."""
        gear = self._pair(nid, 0x6091)  # (motor revolutions, shaft revolutions)
        if gear is not None and (gear[0] != gear[1] or gear[0] == 0):
            raise LinkError(nid, "BadParameter", f"0x6091 gear ratio is {gear[0]}:{gear[1]}; "
                                                 "sarcd controls the motor shaft: set it 1:1")
        feed = self._pair(nid, 0x6092)  # (feed, driving shaft revolutions)
        if feed is None:
            return
        unit = node.position_unit
        one_rev = 2.0 * math.pi / unit.scale if unit is not None else float(node.counts_per_rev)
        if feed[1] == 0 or not math.isclose(feed[0] / feed[1], one_rev, rel_tol=1e-9):
            raise LinkError(nid, "BadParameter", f"0x6092 feed constant is {feed[0]} per "
                            f"{feed[1]} revolutions, but a revolution is {one_rev:.10g} "
                            f"position steps ({unit or 'increments'}): set it so")

    def _pair(self, nid: int, index: int) -> tuple[int, int] | None:
        """Sub-indices 1 and 2 of a record as UNSIGNED32, or None where the drive has none."""
        first, second = self._optional(nid, index, 1), self._optional(nid, index, 2)
        if first is None and second is None:
            return None
        if first is None or second is None:
            raise LinkError(nid, "BadParameter", f"0x{index:04X} has sub-index "
                                                 f"{1 if second is None else 2} but not "
                                                 f"{2 if second is None else 1}")
        return int.from_bytes(first[:4], "little"), int.from_bytes(second[:4], "little")

    def _optional(self, nid: int, index: int, sub: int) -> bytes | None:
        """An object's bytes by a plain upload (it need not be in our EDS, only in the
        drive's), or None where the drive's dictionary has no such object or sub-index."""
        try:
            return self.n[nid].remote.sdo.upload(index, sub)
        except SdoAbortedError as exc:
            if exc.code in (ABORT_NO_OBJECT, ABORT_NO_SUBINDEX):
                return None
            raise self._sdo_error(nid, f"read 0x{index:04X}:{sub}", exc) from None
        except (SdoCommunicationError, can.CanError) as exc:
            raise self._sdo_error(nid, f"read 0x{index:04X}:{sub}", exc) from None

    def _unit(self, nid: int, index: int, decode: Callable[[int], Unit]) -> Unit | None:
        """The drive's SI unit object, decoded; None where its dictionary has no such object."""
        raw = self._optional(nid, index, 0)
        if raw is None:
            return None
        if len(raw) != 4:
            raise LinkError(nid, "BadParameter", f"0x{index:04X} is {len(raw)} bytes, not an "
                                                 "UNSIGNED32")
        try:
            unit = decode(int.from_bytes(raw, "little"))
        except UnitError as exc:
            raise LinkError(nid, "BadParameter", f"0x{index:04X} SI unit {exc}; set the drive "
                                                 "to rad, degree or revolution (per s or min), "
                                                 "or link.units: increments if it reports "
                                                 "increments") from None
        log.info("node %d: 0x%04X: %s per step", nid, index, unit)
        return unit

    def _poll(self, read: Callable[[], int], ok: Callable[[int], bool]) -> int:
        """Read until ``ok`` or ``state_timeout``; returns the last value read."""
        deadline = self.clock() + self.cfg.state_timeout
        value = read()
        while not ok(value) and self.clock() < deadline:
            time.sleep(0.002)
            value = read()
        return value

    def _step(self, nid: int, cw: int, state: str | None) -> None:
        self._write(nid, 0x6040, 0, cw)
        if state is None:
            return
        sw = self._poll(lambda: self._read(nid, 0x6041), lambda v: state_name(v) == state)
        if state_name(sw) == state:
            return
        detail = f"controlword 0x{cw:04X}: statusword 0x{sw:04X} ({state_name(sw)}), " \
                 f"expected {state}"
        if sw & SW_FAULT:
            raise LinkError(nid, "DriveFault", f"{detail}; 0x603F error code "
                                               f"{emcy_text(self._read(nid, 0x603F))}")
        raise LinkError(nid, "StateRefused", detail)

    # -- the cycle ------------------------------------------------------------------------
    def start_cycle(self, k: int) -> None:
        # Anything still queued belongs to an earlier SYNC: judge it now, never as fresh.
        msg = self._recv(0.0)
        while msg is not None:
            self._handle(msg, fresh=False)
            msg = self._recv(0.0)
        for node in self.n.values():
            node.tpdo1 = node.tpdo2 = None
        now = self.clock()
        self._send_heartbeat(now)
        self._send(SYNC_COB, b"")

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout)
        except can.CanError as exc:
            raise LinkError(None, "BusError", str(exc)) from exc

    def collect(self, deadline: float) -> dict[int, Sample]:
        missing = set(self.nodes)
        while missing:
            # Past the deadline, still take what has already arrived (as the native link does):
            # if it was this process that was preempted, the answers to this SYNC are waiting in
            # the socket and are fresh.
            msg = self._recv(max(0.0, deadline - self.clock()))
            if msg is None:
                break
            nid = self._handle(msg, fresh=True)
            if nid in missing and self.n[nid].tpdo1 and self.n[nid].tpdo2:
                missing.discard(nid)
        return {nid: self._sample(nid) for nid in self.nodes if nid not in missing}

    def _handle(self, msg: can.Message, fresh: bool) -> int | None:
        if msg.is_error_frame or msg.is_remote_frame:
            return None
        cob = msg.arbitration_id
        if cob == SYNC_COB:
            raise LinkError(None, "ControllerConflict", "another SYNC producer on the bus")
        nid, kind = self._by_id.get(cob, (None, "unknown"))
        if nid is None:
            if cob != 0x700 + self.cfg.master_id:
                self.bad_frames["unknown_id"] += 1
            return None
        node, data = self.n[nid], bytes(msg.data)
        if kind in ("tpdo1", "tpdo2"):
            codec = self._tpdo1 if kind == "tpdo1" else self._tpdo2
            try:
                values = codec.decode(data)
            except ValueError:
                self.bad_frames["wrong_length"] += 1
                return None
            if not fresh:
                self.bad_frames["late"] += 1
                return None
            setattr(node, kind, values)
            node.t_rx = self.clock()
        elif kind == "emcy" and len(data) >= 3:
            code = int.from_bytes(data[0:2], "little")
            # An error reset (0x0000) that leaves the generic error bit set resets one error,
            # not the drive's fault (CANopenNode's heartbeat consumer, its master back, while
            # the fault it caused stands): the fault keeps the EMCY that names it. Any other
            # bit left (a standing warning of the manufacturer's) does not keep it.
            if code or not data[2] & ERROR_REGISTER_GENERIC:
                node.emcy = code
            if code:
                log.warning("node %d: %s, error register 0x%02X", nid, emcy_text(node.emcy),
                            data[2])
        elif kind == "heartbeat" and data and data[0] & 0x7F != 0x05:
            raise LinkError(nid, "DriveNmt", "heartbeat shows "
                            f"{NMT_NAMES.get(data[0] & 0x7F, hex(data[0]))}, not OPERATIONAL")
        elif kind == "rpdo":
            raise LinkError(nid, "ControllerConflict", f"another master's RPDO on 0x{cob:03X}")
        return nid

    def _sample(self, nid: int) -> Sample:
        node = self.n[nid]
        (sw, pos), (vel, _torque) = node.tpdo1, node.tpdo2
        state = state_name(sw)
        fault = None
        if sw & SW_FAULT or node.emcy:
            kind = "EncoderError" if node.emcy & 0xFF00 == 0x7300 else "DriveFault"
            code = emcy_text(node.emcy) if node.emcy else "no EMCY"
            fault = (kind, f"node {nid}: statusword 0x{sw:04X} ({state}), {code}")
        enabled = state == "OPERATION ENABLED" and bool(sw & SW_FOLLOWING)
        why = None if enabled else f"statusword 0x{sw:04X}: {state}" + (
            ", bit 12 clear: not following the target torque" if state == "OPERATION ENABLED"
            else "")
        pos = node.unwrap(pos)
        q = position_from_counts(pos, node.counts_per_rev) if node.position_unit is None \
            else pos * node.position_unit.scale
        qdot = vel * 2.0 * math.pi / node.counts_per_rev if node.velocity_unit is None \
            else vel * node.velocity_unit.scale
        return Sample(q=q, qdot=qdot, t_rx=node.t_rx,
                      enabled=enabled, fault=fault, why_disabled=why)

    def command(self, node: int, current: float, enable: bool) -> None:
        n = self.n[node]
        torque = round(current * self.cfg.torque_constant / n.rated_torque * 1e3)
        torque = max(-32768, min(32767, torque))
        n.controlword = CW_ENABLE_OPERATION if enable else CW_SWITCH_ON
        self._send(0x200 + node, self._rpdo.encode((n.controlword, torque)))

    def disarm(self) -> None:
        """Zero torque, then the configured stop, each made effective by a SYNC; then NMT
        pre-operational. Never raises."""
        stop = STOP_CONTROLWORD[self.cfg.stop]
        try:
            for cw in (None, stop):
                for nid, node in self.n.items():
                    self._send(0x200 + nid, self._rpdo.encode(
                        (node.controlword if cw is None else cw, 0)))
                self._send(SYNC_COB, b"")
            for node in self.n.values():
                # Sent again (a frame of this one failed), the zero round must not put
                # Enable operation back: the stop is the controlword from now on.
                node.controlword = stop
            for nid in self.nodes:
                self._send(0x000, bytes([0x80, nid]))
        except Exception as exc:  # the stop path must finish whatever the bus does
            self.send_errors += 1  # so that the daemon sends the disarm again
            log.error("disarm: %s", exc)
