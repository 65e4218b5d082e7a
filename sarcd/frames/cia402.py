"""CANopen's predefined connection set (CiA 301), with ``dbc/cia402.dbc``'s layouts.

A COB-ID is a function code (the ID's top four bits) plus a 7-bit node id. The DBC holds node
1's frames (and the ones no node owns: NMT, SYNC, and the master's heartbeat at node 127); node
N's frame of a function is that frame's ID - 1 + N. The PDO layouts are the ones sarcd's link
maps (``tests/test_cia402_dbc.py`` checks them against the EDS); a drive whose PDOs another
master mapped sends frames that fit them only by chance, which the length check mostly shows.
"""

from __future__ import annotations

from pathlib import Path

from sarcd.frames.codec import DBC_DIR, FrameError, MessageLayout, read_dbc

DBC_PATH = DBC_DIR / "cia402.dbc"
NODE_BITS = 7
NODE_MASK = (1 << NODE_BITS) - 1
TEMPLATE_NODE = 1

# CiA 301's function codes, to name a frame the DBC does not describe: a node's, and the
# broadcast ones (node id 0).
NODE_FUNCTIONS = {0x080: "EMCY", 0x180: "TPDO1", 0x200: "RPDO1", 0x280: "TPDO2",
                  0x300: "RPDO2", 0x380: "TPDO3", 0x400: "RPDO3", 0x480: "TPDO4",
                  0x500: "RPDO4", 0x580: "SDO response", 0x600: "SDO request",
                  0x700: "heartbeat"}
BROADCAST = {0x000: "NMT", 0x080: "SYNC", 0x100: "TIME"}
HEARTBEAT = 0x700  # also node guarding's: the master's remote request, the node's reply


class Cia402Protocol:
    """Every message of the CiA 402 DBC, for any node."""

    def __init__(self, dbc_path: str | Path = DBC_PATH) -> None:
        self.dbc_path = Path(dbc_path)
        self.db, messages = read_dbc(dbc_path, lambda s: not s.is_float,
                                     "little-endian integer signals")
        self.messages = {m.name: MessageLayout(m.name, m.length, sigs, checked=True)
                         for m, sigs in messages}
        self.by_id = {m.frame_id: self.messages[m.name] for m, _ in messages}
        self.by_function = {m.frame_id & ~NODE_MASK: self.messages[m.name] for m, _ in messages
                            if m.frame_id & NODE_MASK == TEMPLATE_NODE}

    def identify(self, arbitration_id: int) -> tuple[MessageLayout, int | None]:
        """The message and node of a COB-ID (None for NMT and SYNC, which no node sends);
        FrameError("unknown_id") naming CiA 301's function for a frame not in the DBC."""
        node = arbitration_id & NODE_MASK
        layout = self.by_id.get(arbitration_id)
        if layout is not None:
            return layout, node or None
        function = arbitration_id & ~NODE_MASK  # none above 0x7FF: 29-bit IDs are no one's
        layout = self.by_function.get(function)
        if layout is not None and node:
            return layout, node
        if node:
            what = NODE_FUNCTIONS.get(function)
            where = f"({what} of node {node}) " if what else ""
        else:
            what = BROADCAST.get(arbitration_id)
            where = f"({what}) " if what else ""
        raise FrameError("unknown_id", f"0x{arbitration_id:03X} {where}is not in "
                                       f"{self.dbc_path.name}")

