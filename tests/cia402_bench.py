"""The emulated CiA 402 drive on a virtual bus with the test as its clock (``bench``): every
frame is handed to the drive at a chosen time and every frame it sends is read back from the
other end, so nothing depends on scheduling."""

from __future__ import annotations

import struct
import uuid

import can
import pytest

from drive_emulator.cia402 import Cia402Config, Cia402Drive
from drive_emulator.cia402_power import PowerState

SYNC = (0x080, b"")


class Bench:
    def __init__(self, cfg: Cia402Config | None = None) -> None:
        channel = f"cia402-drive-{uuid.uuid4()}"
        self.t = 0.0
        self.drive = Cia402Drive(can.Bus(interface="virtual", channel=channel), 1, cfg,
                                 clock=lambda: self.t)
        self.master = can.Bus(interface="virtual", channel=channel)
        self.other: list[tuple[int, bytes]] = []  # frames that came with SDO responses
        self.drive.boot()

    def close(self) -> None:
        self.drive.bus.shutdown()
        self.master.shutdown()

    def send(self, cob: int, data: bytes = b"", dt: float = 0.0) -> list[tuple[int, bytes]]:
        self.t += dt
        self.drive.handle(can.Message(arbitration_id=cob, data=data, is_extended_id=False),
                          self.t)
        return self.frames()

    def tick(self, dt: float) -> list[tuple[int, bytes]]:
        self.t += dt
        self.drive.tick(self.t)
        return self.frames()

    def frames(self) -> list[tuple[int, bytes]]:
        out = []
        msg = self.master.recv(0.0)
        while msg is not None:
            out.append((msg.arbitration_id, bytes(msg.data)))
            msg = self.master.recv(0.0)
        return out

    def sdo(self, request: bytes) -> bytes:
        frames = self.send(0x601, request)
        [data] = [d for c, d in frames if c == 0x581]
        self.other += [(c, d) for c, d in frames if c != 0x581]
        return data

    def upload(self, index: int, sub: int = 0) -> bytes:
        return self.sdo(struct.pack("<BHBI", 0x40, index, sub, 0))

    def download(self, index: int, sub: int, value: int, size: int) -> bytes:
        cmd = 0x23 | (4 - size) << 2
        raw = value.to_bytes(size, "little", signed=value < 0).ljust(4, b"\0")
        return self.sdo(struct.pack("<BHB", cmd, index, sub) + raw)

    def read(self, index: int, sub: int = 0, signed: bool = False) -> int:
        data = self.upload(index, sub)
        assert data[0] & 0xE3 == 0x43, f"abort {data.hex()}"
        size = 4 - (data[0] >> 2 & 3)
        return int.from_bytes(data[4:4 + size], "little", signed=signed)

    def write(self, index: int, sub: int, value: int, size: int) -> None:
        data = self.download(index, sub, value, size)
        assert data[0] == 0x60, f"abort 0x{struct.unpack_from('<I', data, 4)[0]:08X}"

    def remap(self, com: int, entries: list[int]) -> None:
        """Map ``entries`` into the PDO whose communication object is ``com``, in the order
        CiA 301 asks: invalidate it, clear sub 0, the entries, sub 0, valid again."""
        cob = self.read(com, 1)
        self.write(com, 1, cob | 0x80000000, 4)
        self.write(com + 0x200, 0, 0, 1)
        for sub, entry in enumerate(entries, start=1):
            self.write(com + 0x200, sub, entry, 4)
        self.write(com + 0x200, 0, len(entries), 1)
        self.write(com, 1, cob & ~0x80000000, 4)

    def operational_enabled(self, mode: int = 10) -> None:
        """Operational and Operation enabled in ``mode`` (0: no mode chosen, CST by default)."""
        self.send(0x000, bytes([0x01, 1]))
        if mode:
            self.write(0x6060, 0, mode, 1)
        for cw in (0x06, 0x07, 0x0F):
            self.write(0x6040, 0, cw, 2)
        assert self.drive.power.state is PowerState.OPERATION_ENABLED
        self.frames()


@pytest.fixture
def bench():
    made = []

    def make(cfg: Cia402Config | None = None) -> Bench:
        b = Bench(cfg)
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


def abort_code(data: bytes) -> int:
    assert data[0] == 0x80, f"not an abort: {data.hex()}"
    return struct.unpack_from("<I", data, 4)[0]


def tpdos(frames: list[tuple[int, bytes]]) -> dict[int, tuple[int, ...]]:
    out = {}
    for cob, data in frames:
        if cob == 0x181:
            out[cob] = struct.unpack("<Hi", data)
        elif cob == 0x281:
            out[cob] = struct.unpack("<ih", data)
    return out


def emcys(frames: list[tuple[int, bytes]]) -> list[tuple[int, int]]:
    return [struct.unpack_from("<HB", d) for c, d in frames if c == 0x081]
