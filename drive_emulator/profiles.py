"""What the emulated drives speak: profile kind -> its ``profile:`` section's schema and what
serves it. A new profile is its own module and one line here."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import can

from drive_emulator import bank, cia402, odrive

if TYPE_CHECKING:
    from drive_emulator.config import EmulatorConfig


class Emulate(Protocol):
    def __call__(self, bus: can.BusABC, params: Any, drives: Sequence[EmulatorConfig],
                 should_stop: Callable[[], bool]) -> dict[str, dict[str, Any]]: ...


@dataclass(frozen=True)
class Emulated:
    params: type  # the profile: section's schema
    # Serve one single-drive config each (from config.drives_of) until should_stop(); what
    # each did, by node id.
    emulate: Emulate
    # What the drives at these nodes receive (the bus's kernel filters), or None for every
    # frame: a CiA 402 master may move a PDO's COB-ID by SDO while the drive runs, and an
    # ODrive axis past the first has its own connection, opened unfiltered.
    receive_ids: Callable[[Sequence[int]], list[int]] | None
    # It reads the top-level drive: and faults: sections (the native drive's watchdog and
    # fault injection, --inject); the others refuse them.
    native_sections: bool


PROFILES: dict[str, Emulated] = {
    "native": Emulated(bank.NativeDrive, bank.emulate, bank.native_receive_ids,
                       native_sections=True),
    "cia402": Emulated(cia402.Cia402Config, cia402.emulate, None, native_sections=False),
    "odrive": Emulated(odrive.EmulatedODrive, odrive.emulate, None, native_sections=False),
}
KINDS: dict[str, type] = {kind: e.params for kind, e in PROFILES.items()}
