"""The emulated CiA 402 drive: the plant behind a CANopen slave in cyclic synchronous torque.

python-canopen's ``LocalNode`` holds the object dictionary (from ``dbc/cia402.eds``) and serves
SDO; everything with timing is ours, driven from one receive loop: the NMT slave (boot-up,
pre-operational, operational, stopped, resets), the heartbeat producer and consumer, EMCY, the
power state machine (``cia402_power``), and the PDOs. A synchronous TPDO is sampled at the SYNC
and sent right after it; a synchronous RPDO is held and applied at the next SYNC, so a target
torque computed from sample k acts from SYNC k+1 on: the standard one-cycle delay.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import canopen
from canopen import objectdictionary
from canopen.sdo import SdoAbortedError

from drive_emulator.cia402_power import PowerMachine, PowerState
from drive_emulator.plant_clock import PlantClock
from sarcd.link.cia402 import DEFAULT_EDS
from sarcd.link.cia402_units import Unit, UnitError, position_unit, velocity_unit
from sarcd.link.pdo_codec import MappingError, PdoCodec, entries_from_od
from sarcd.plant.encoder import wrap_int32
from sarcd.plant.plant import Plant, PlantParams
from sarcd.schema import option

if TYPE_CHECKING:
    from drive_emulator.config import EmulatorConfig

log = logging.getLogger("drive-emulator.cia402")

NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
CST = 10
SUPPORTED_MODES = (CST,)

# EMCY codes (CiA 301 / CiA 402) this drive raises.
EMCY_HEARTBEAT = 0x8130  # heartbeat consumer: the master's heartbeat stopped
EMCY_PDO_LENGTH = 0x8210  # an RPDO shorter than its mapping: not processed
EMCY_PDO_LENGTH_EXCEEDED = 0x8220  # longer: processed, and reported (as CANopenNode does)
EMCY_SYNC = 0x8700  # sync controller: no SYNC within the timeout while enabled
ERROR_REGISTER_GENERIC, ERROR_REGISTER_CURRENT, ERROR_REGISTER_COMMUNICATION = 0x01, 0x02, 0x10

ABORT_VALUE_RANGE = 0x06090030
ABORT_UNSUPPORTED_ACCESS = 0x06010000
PDO_INVALID = 0x80000000  # COB-ID bit 31: the PDO does not exist
ABORT_VALUE_TOO_LOW = 0x06090032

SYNC_TYPES = range(0, 241)  # 0 acyclic synchronous, 1..240 every n-th SYNC
EVENT_TYPES = (254, 255)


@dataclass(frozen=True)
class Cia402Config:
    """The drive's own parameters; the plant behind it is the emulator's ``plant:``."""

    torque_constant: float = option(0.1, unit="Nm/A", gt=0.0,
                                    doc="motor torque constant (0x2000): target torque to current")
    rated_torque: int = option(200, unit="mNm", ge=1, le=2**32 - 1,
                               doc="motor rated torque 0x6076, the unit of 0x6071/0x6072/0x6077")
    max_torque: int = option(20000, unit="1/1000 rated", ge=0, le=65535,
                             doc="max torque 0x6072 at boot: target torques beyond it are "
                                 "clamped (statusword bit 11)")
    heartbeat_ms: int = option(100, unit="ms", ge=0, le=65535,
                               doc="producer heartbeat time 0x1017 at boot (0 = none)")
    sync_timeout_ms: float = option(50.0, unit="ms", gt=0.0, le=10_000.0,
                                    doc="no SYNC for this long while Operation enabled: "
                                        "fault, EMCY 0x8700")
    poll_ms: float = option(1.0, unit="ms", gt=0.0, le=50.0,
                            doc="longest wait for a frame before the timers are checked")
    position_unit: int | None = option(None, ge=0, le=2**32 - 1,
                                       doc="SI unit position 0x60A8, e.g. 0xFF410000 = 0.1 "
                                           "degree; null = no 0x60A8, 0x6064 in increments")
    velocity_unit: int | None = option(None, ge=0, le=2**32 - 1,
                                       doc="SI unit velocity 0x60A9, e.g. 0xFDB44700 = 0.001 "
                                           "rpm; null = no 0x60A9, 0x606C in increments/s")
    position_offset: int = option(0, unit="0x6064's unit", ge=-2**31, le=2**31 - 1,
                                  doc="position actual value 0x6064 at the motor's q = 0 (an "
                                      "absolute multi-turn encoder reads wherever its axis "
                                      "stands); 0x6064 rolls over at the INT32 limits")

    def __post_init__(self) -> None:
        for name, decode in (("position_unit", position_unit), ("velocity_unit", velocity_unit)):
            value = getattr(self, name)
            if value is not None:
                try:
                    decode(value)
                except UnitError as exc:
                    raise ValueError(f"{name}: {exc}") from None


class _Tx:
    """What LocalNode's SDO server and EMCY producer send through: our bus, not a Network."""

    def __init__(self, send: Callable[[int, bytes], None]) -> None:
        self.send_message = send


@dataclass
class _Pdo:
    cob_id: int
    trans_type: int
    codec: PdoCodec
    inhibit_s: float = 0.0
    event_s: float = 0.0
    last_sent: bytes | None = None
    t_sent: float = -1e9


class Cia402Drive:
    """One CiA 402 node. ``handle`` every frame and ``tick`` every few ms, or ``run``."""

    def __init__(self, bus: can.BusABC, node_id: int, cfg: Cia402Config | None = None,
                 plant: PlantParams | None = None, eds: Path = DEFAULT_EDS,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id {node_id} outside 1..127")
        self.bus, self.id, self.cfg, self.clock = bus, node_id, cfg or Cia402Config(), clock
        self.od = canopen.import_od(str(eds), node_id)
        self._position_scale = self._add_unit(0x60A8, "SI unit position",
                                              self.cfg.position_unit, position_unit)
        self._velocity_scale = self._add_unit(0x60A9, "SI unit velocity",
                                              self.cfg.velocity_unit, velocity_unit)
        self.node = canopen.LocalNode(node_id, self.od)
        # The heartbeat is ours (timed by our loop); python-canopen's would start a thread.
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_write_callback(self._on_sdo_write)
        self.node.add_read_callback(self._on_sdo_read)
        self.node.sdo.network = self.node.emcy.network = _Tx(self._send)
        self.plant = Plant(plant or PlantParams())
        self.encoder = self.plant.p.encoder
        self.counts: Counter[str] = Counter()
        self.plant_clock = PlantClock(self.plant, self.counts)
        self.emcy_sent: list[int] = []
        self.nmt = NMT_INITIALISING
        self._fault_request: int | None = None  # from another thread: inject_fault
        self._lock = threading.Lock()
        self._dirty = False
        self._reset_application()

    def _add_unit(self, index: int, name: str, value: int | None,
                  decode: Callable[[int], Unit]) -> float | None:
        """The SI unit object, in the dictionary only when configured (drives whose firmware
        predates the objects have none: a master must cope with either); its scale."""
        if value is None:
            return None
        var = objectdictionary.ODVariable(name, index, 0)
        var.data_type, var.access_type, var.default = objectdictionary.UNSIGNED32, "ro", value
        self.od.add_object(var)
        return decode(value).scale

    # -- state that a reset restores ----------------------------------------------------
    def _reset_application(self) -> None:
        self.node.data_store.clear()
        self.power = PowerMachine()
        self.mode = 0
        self.controlword = 0
        self.target = 0  # 0x6071, thousandths of rated torque
        self.limited = False
        self.error_code = 0
        self.error_register = 0
        self._pending_rpdo: dict[int, bytes] = {}  # cob -> frame, applied at the next SYNC
        self._t_sync: float | None = None  # last SYNC while Operation enabled
        for index, sub, value in ((0x6076, 0, self.cfg.rated_torque),
                                  (0x6072, 0, self.cfg.max_torque),
                                  (0x2000, 0, round(self.cfg.torque_constant * 1e6)),
                                  (0x608F, 1, self.encoder.counts_per_rev)):
            self._store(index, sub, value)
        self._reset_communication()

    def _reset_communication(self) -> None:
        for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
            del self.node.data_store[index]
        self._store(0x1017, 0, self.cfg.heartbeat_ms)
        self._sync_count = 0
        self._t_master: float | None = None  # last master heartbeat (consumer armed)
        # The consumer's error bit (CANopenNode's CO_EM_HEARTBEAT_CONSUMER): set at a timeout,
        # reset, with EMCY 0x0000, by the master's next heartbeat.
        self._heartbeat_lost = False
        self._t_heartbeat = -1e9
        self._configure()

    def _store(self, index: int, sub: int, value: int) -> None:
        obj = self.od[index] if sub == 0 and isinstance(self.od[index],
                                                        objectdictionary.ODVariable) \
            else self.od[index][sub]
        self.node.data_store.setdefault(index, {})[sub] = obj.encode_raw(value)

    def _get(self, index: int, sub: int = 0) -> int:
        obj = self.od[index]
        if not isinstance(obj, objectdictionary.ODVariable):
            obj = obj[sub]
        raw = self.node.data_store.get(index, {}).get(sub)
        return obj.decode_raw(raw) if raw is not None else obj.default

    def _configure(self) -> None:
        """Cache what the cycle needs from the dictionary; after boot and every SDO write."""
        self.heartbeat_s = self._get(0x1017) * 1e-3
        consumer = self._get(0x1016, 1)
        self.master_id, self.consumer_s = (consumer >> 16) & 0x7F, (consumer & 0xFFFF) * 1e-3
        self.sync_cob = self._get(0x1005) & 0x7FF
        self.rated_torque = self._get(0x6076) * 1e-3  # Nm
        self.max_torque = self._get(0x6072)
        self.kt = self._get(0x2000) * 1e-6  # Nm/A
        self.tpdos = self._pdos(0x1800, 0x1A00, receive=False)
        self.rpdos = {p.cob_id: p for p in self._pdos(0x1400, 0x1600, receive=True)}

    def _pdos(self, com: int, mapping: int, receive: bool) -> list[_Pdo]:
        pdos = []
        for n in range(512):
            if com + n not in self.od:
                break
            cob = self._get(com + n, 1)
            if cob & 0x80000000:
                continue
            words = [self._get(mapping + n, s) for s in range(1, self._get(mapping + n) + 1)]
            codec = PdoCodec(entries_from_od(self.od, words, receive))
            pdo = _Pdo(cob & 0x7FF, self._get(com + n, 2), codec)
            if not receive:
                pdo.inhibit_s = self._get(com + n, 3) * 1e-4
                pdo.event_s = self._get(com + n, 5) * 1e-3
            pdos.append(pdo)
        return pdos

    def run(self, should_stop: Callable[[], bool]) -> None:
        """Boot and serve the bus until ``should_stop()`` (a thread's target)."""
        serve(self.bus, [self], should_stop, self.clock)

    # -- SDO hooks (called by LocalNode inside sdo.on_request) ----------------------------
    def _live(self, index: int) -> int | None:
        if index == 0x6041:
            return self.power.statusword(self.limited, following=self.mode == CST)
        if index == 0x6064:
            return self._position_actual()
        if index == 0x606C:
            return self._velocity_actual()
        if index == 0x6077:
            return self._torque_actual()
        return {0x6040: self.controlword, 0x6060: self.mode, 0x6061: self.mode,
                0x6071: self.target, 0x603F: self.error_code,
                0x1001: self._error_register()}.get(index)

    def _error_register(self) -> int:
        """0x1001 as CANopenNode computes it before each EMCY: the fault's bits, and the
        communication bit while the heartbeat consumer's error is set."""
        return self.error_register | (ERROR_REGISTER_COMMUNICATION if self._heartbeat_lost
                                      else 0)

    def _on_sdo_read(self, index: int, subindex: int, od: objectdictionary.ODVariable
                     ) -> int | None:
        return self._live(index)

    def _on_sdo_write(self, index: int, subindex: int, od: objectdictionary.ODVariable,
                      data: bytes) -> None:
        value = od.decode_raw(data)
        if index == 0x6060:
            if value not in SUPPORTED_MODES:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.mode = value
        elif index == 0x6040:
            self._apply_controlword(value)
        elif index == 0x6071:
            self.target = value
        elif index == 0x2001 and value:
            self.trip(value)
        elif index in (0x2000, 0x6076) and value == 0:
            raise SdoAbortedError(ABORT_VALUE_TOO_LOW)  # the torque <-> current conversion
        elif (0x1400 <= index <= 0x15FF or 0x1800 <= index <= 0x19FF) and subindex == 2 and \
                value not in SYNC_TYPES and value not in EVENT_TYPES:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # RTR-only types are not supported
        elif (0x1400 <= index <= 0x15FF or 0x1800 <= index <= 0x19FF) and subindex == 1:
            self._check_cob_id(index, value)
        elif 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF:
            # CiA 301 (and CANopenNode, which enforces it): a mapping changes only while its
            # PDO does not exist, and its entries only while sub 0 is 0.
            if not self._get(index - 0x200, 1) & PDO_INVALID or \
                    (subindex > 0 and self._get(index) != 0):
                raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)
            self._check_mapping(index, subindex, value)
        # A parameter the cycle caches: re-read them all (which restarts the PDO timers).
        self._dirty = self._dirty or index not in (0x6040, 0x6060, 0x6071, 0x2001)

    def _check_cob_id(self, index: int, value: int) -> None:
        """A valid PDO keeps its COB-ID (invalidate it first), and one with nothing mapped
        cannot be made valid."""
        old = self._get(index, 1)
        if value & PDO_INVALID:
            return
        if not old & PDO_INVALID and value & 0x7FF != old & 0x7FF:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if self._get(index + 0x200) == 0:
            raise SdoAbortedError(ABORT_VALUE_RANGE)

    def _check_mapping(self, index: int, subindex: int, value: int) -> None:
        """Refuse a write that would leave an active mapping unusable (CiA 301 aborts)."""
        if subindex > 0:  # an entry is checked alone (sub 0 is 0 while entries are written)
            words = [value]
        else:
            if value > 8:
                raise SdoAbortedError(0x06040042)
            words = [self._get(index, s) for s in range(1, value + 1)]
        try:
            entries_from_od(self.od, words, receive=index < 0x1A00)
        except MappingError as exc:
            raise SdoAbortedError(exc.abort) from None

    # -- the bus --------------------------------------------------------------------------
    def _send(self, cob_id: int, data: bytes | bytearray | Sequence[int]) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=cob_id, data=bytes(data),
                                      is_extended_id=False))
        except can.CanError as exc:
            self.counts["send_error"] += 1
            log.debug("send failed: %s", exc)

    def boot(self) -> None:
        """Power-on or NMT reset: boot-up message, then pre-operational."""
        self.nmt = NMT_INITIALISING
        self._send(0x700 + self.id, b"\x00")
        self.nmt = NMT_PRE_OPERATIONAL
        self.power.initialised()
        log.info("node %d: boot-up, pre-operational", self.id)

    def handle(self, msg: can.Message, now: float) -> None:
        if msg.is_remote_frame or msg.is_error_frame:
            return
        self._advance(now)
        cob, data = msg.arbitration_id, bytes(msg.data)
        if cob == 0x000:
            self._on_nmt(data)
        elif self.nmt == NMT_STOPPED:
            self.counts["ignored_stopped"] += 1
        elif cob == 0x600 + self.id:
            self._dirty = False
            self.node.sdo.on_request(cob, data, now)
            if self._dirty:
                self._configure()
        elif cob == self.sync_cob:
            self._on_sync(now)
        elif cob in self.rpdos:
            self._on_rpdo(self.rpdos[cob], data)
        elif self.master_id and cob == 0x700 + self.master_id and \
                self.nmt in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            self._t_master = now
            if self._heartbeat_lost:
                self._heartbeat_lost = False
                self._emcy(0x0000, self._error_register())  # the consumer's error reset

    def _on_nmt(self, data: bytes) -> None:
        if len(data) != 2 or data[1] not in (0, self.id):
            return
        cmd = data[0]
        was = self.nmt
        if cmd == 0x01:
            self.nmt = NMT_OPERATIONAL
        elif cmd == 0x02:
            self.nmt = NMT_STOPPED
        elif cmd == 0x80:
            self.nmt = NMT_PRE_OPERATIONAL
        elif cmd == 0x81:
            self._reset_application()
            self.boot()
        elif cmd == 0x82:
            self._reset_communication()
            self.boot()
        else:
            return
        self.counts[f"nmt_{cmd:#04x}"] += 1
        if self.nmt != NMT_OPERATIONAL:
            self._pending_rpdo.clear()  # a set-point received before is not applied later
        if self.nmt not in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            self._t_master = None  # the heartbeat consumer works in those two states only
        if was == NMT_OPERATIONAL and self.nmt != NMT_OPERATIONAL and self.power.output_on:
            # Abort connection option code 2 (0x6007): the PDOs stop, so Disable voltage.
            log.warning("node %d: left operational while enabled: disable voltage", self.id)
            self._apply_controlword(0x0000)
        if self.heartbeat_s:
            self._t_heartbeat = -1e9  # a state change is announced at once

    def _on_sync(self, now: float) -> None:
        self.counts["sync"] += 1
        if self.power.output_on:
            self._t_sync = now
        if self.nmt != NMT_OPERATIONAL:
            return
        self._sync_count += 1
        for pdo in self.tpdos:
            if pdo.trans_type in SYNC_TYPES:
                frame = self._tpdo_frame(pdo)
                due = (frame != pdo.last_sent) if pdo.trans_type == 0 else \
                    self._sync_count % pdo.trans_type == 0
                if due:
                    self._send_tpdo(pdo, frame, now)
        pending, self._pending_rpdo = self._pending_rpdo, {}
        for cob, frame in pending.items():
            self._apply_rpdo(self.rpdos[cob], frame)

    def _on_rpdo(self, pdo: _Pdo, data: bytes) -> None:
        if self.nmt != NMT_OPERATIONAL:
            self.counts["rpdo_not_operational"] += 1
            return
        if len(data) < pdo.codec.size:
            self.counts["rpdo_bad_length"] += 1
            self._emcy(EMCY_PDO_LENGTH, ERROR_REGISTER_COMMUNICATION)
            return
        if len(data) > pdo.codec.size:
            self.counts["rpdo_bad_length"] += 1
            self._emcy(EMCY_PDO_LENGTH_EXCEEDED, ERROR_REGISTER_COMMUNICATION)
            data = data[:pdo.codec.size]
        self.counts["rpdo"] += 1
        if pdo.trans_type in EVENT_TYPES:
            self._apply_rpdo(pdo, data)
        else:
            self._pending_rpdo[pdo.cob_id] = data  # the latest before the SYNC wins

    def _apply_rpdo(self, pdo: _Pdo, data: bytes) -> None:
        for (index, sub), value in zip(pdo.codec.keys, pdo.codec.decode(data), strict=True):
            if index == 0x6040:
                self._apply_controlword(value)
            elif index == 0x6071:
                self.target = value
            else:
                obj = self.od[index] if sub == 0 else self.od[index][sub]
                try:
                    self.node.set_data(index, sub, obj.encode_raw(value), check_writable=True)
                except SdoAbortedError:
                    self.counts["rpdo_refused"] += 1

    def _apply_controlword(self, cw: int) -> None:
        before = self.power.state
        self.controlword = cw
        self.power.controlword(cw)
        if self.power.state is not before:
            log.info("node %d: %s -> %s", self.id, before.value, self.power.state.value)
            if before is PowerState.FAULT:
                self.error_code = self.error_register = 0
                self._emcy(0x0000, self._error_register())  # error reset
            if self.power.output_on:
                self._t_sync = None  # the SYNC watch starts at the first SYNC from now

    def _tpdo_frame(self, pdo: _Pdo) -> bytes:
        return pdo.codec.encode([self._live(index) for index, _ in pdo.codec.keys])

    def _send_tpdo(self, pdo: _Pdo, frame: bytes, now: float) -> None:
        pdo.last_sent, pdo.t_sent = frame, now
        self._send(pdo.cob_id, frame)
        self.counts["tpdo"] += 1

    # -- the plant ------------------------------------------------------------------------
    def output_current(self) -> float:
        # Out of CST a real drive runs another loop on other set-points, and says so by
        # statusword bit 12; this one has no other loop, so it holds zero torque.
        if not self.power.output_on or self.mode != CST:
            self.limited = False
            return 0.0
        limit = self.max_torque
        target = max(-limit, min(limit, self.target))
        if self.limited != (target != self.target):
            self.limited = target != self.target
            if self.limited:
                self.counts["torque_clamped"] += 1
        return target * 1e-3 * self.rated_torque / self.kt

    def _advance(self, now: float) -> None:
        self.plant_clock.advance_to(now, self.output_current)

    def _position_actual(self) -> int:
        position = self.plant.feedback().counts
        if self._position_scale is not None:
            # The encoder's count, expressed in the unit: a drive in 0.1 degree with a
            # 16384-count encoder still resolves only what its encoder does.
            position = round(position * self.encoder.rad_per_count / self._position_scale)
        return wrap_int32(position + self.cfg.position_offset)

    def _velocity_actual(self) -> int:
        scale = self._velocity_scale or self.encoder.rad_per_count
        v = self.plant.feedback().velocity / scale
        return max(-2**31, min(2**31 - 1, round(v)))

    def _torque_actual(self) -> int:
        t = self.plant.current * self.kt / self.rated_torque * 1e3
        return max(-32768, min(32767, round(t)))

    # -- faults ---------------------------------------------------------------------------
    def inject_fault(self, code: int) -> None:
        """Trip a fault with this EMCY code at the next tick (safe from another thread)."""
        with self._lock:
            self._fault_request = code

    def trip(self, code: int) -> None:
        if not self.power.fault():
            return
        register = ERROR_REGISTER_GENERIC | (
            ERROR_REGISTER_COMMUNICATION if code & 0xFF00 in (0x8100, 0x8200, 0x8700)
            else ERROR_REGISTER_CURRENT if code & 0xF000 == 0x2000 else 0)
        self.error_code, self.error_register = code, register
        self.counts[f"fault_{code:04X}"] += 1
        log.warning("node %d: fault 0x%04X, output off", self.id, code)
        self._emcy(code, register)

    def _emcy(self, code: int, register: int) -> None:
        self.emcy_sent.append(code)
        self.node.emcy.send(code, register)

    def tick(self, now: float) -> None:
        """Timers: faults, heartbeat consumer and producer, SYNC watch, event TPDOs."""
        self._advance(now)
        with self._lock:
            request, self._fault_request = self._fault_request, None
        if request is not None:
            self.trip(request)
        if self.power.state is PowerState.FAULT_REACTION_ACTIVE:
            self.power.reaction_done()  # the output went off at the trip
        if self.power.output_on and self._t_sync is not None and \
                now - self._t_sync > self.cfg.sync_timeout_ms * 1e-3:
            self.trip(EMCY_SYNC)
        if self._t_master is not None and self.consumer_s and \
                now - self._t_master > self.consumer_s:
            self._t_master = None  # re-armed by the next heartbeat
            self._heartbeat_lost = True
            if self.power.output_on:
                self.trip(EMCY_HEARTBEAT)
            else:
                self._emcy(EMCY_HEARTBEAT, self._error_register())
        if self.heartbeat_s and now - self._t_heartbeat >= self.heartbeat_s:
            self._t_heartbeat = now
            self._send(0x700 + self.id, bytes([self.nmt]))
        if self.nmt == NMT_OPERATIONAL:
            for pdo in self.tpdos:
                if pdo.trans_type in EVENT_TYPES:
                    self._event_tpdo(pdo, now)

    def _event_tpdo(self, pdo: _Pdo, now: float) -> None:
        frame = self._tpdo_frame(pdo)
        if now - pdo.t_sent < pdo.inhibit_s:
            return
        timer = pdo.event_s and now - pdo.t_sent >= pdo.event_s
        if frame != pdo.last_sent or timer:
            self._send_tpdo(pdo, frame, now)


def serve(bus: can.BusABC, drives: Sequence[Cia402Drive], should_stop: Callable[[], bool],
          clock: Callable[[], float] = time.monotonic) -> None:
    """Boot every drive, then serve the bus until ``should_stop()``: N nodes, one loop."""
    for d in drives:
        d.boot()
    poll = min(d.cfg.poll_ms for d in drives) * 1e-3
    while not should_stop():
        msg = bus.recv(timeout=poll)
        while msg is not None:  # everything queued before the timers look
            now = clock()
            for d in drives:
                d.handle(msg, now)
            msg = bus.recv(timeout=0.0)
        now = clock()
        for d in drives:
            d.tick(now)


def emulate(bus: can.BusABC, params: Cia402Config, drives: Sequence[EmulatorConfig],
            should_stop: Callable[[], bool],
            clock: Callable[[], float] = time.monotonic) -> dict[str, dict[str, Any]]:
    """``drive-emulator --profile cia402``: ``drives`` (one single-drive config each, its node
    id and plant) served until ``should_stop()``; what each did, by node."""
    nodes = [Cia402Drive(bus, d.bus.node_id, params, d.plant, clock=clock) for d in drives]
    serve(bus, nodes, should_stop, clock)
    return {str(n.id): {"frames": dict(n.counts), "state": n.power.state.value,
                        "emcy": [f"0x{c:04X}" for c in n.emcy_sent]} for n in nodes}
