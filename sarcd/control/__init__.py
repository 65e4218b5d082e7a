"""Control laws and the references they track: pure code, no clock, no I/O."""

from sarcd.control.base import Controller, Output, Reference
from sarcd.control.pd import PDController, PDParams
from sarcd.control.sarc import SarcController, SarcParams

# The law registry: kind -> (its parameters, its controller). The kind is also the name of the
# law's config section; a new law is one module here plus one line.
LAWS: dict[str, tuple[type, type]] = {"sarc": (SarcParams, SarcController),
                                      "pd": (PDParams, PDController)}

# Every estimate any law has, in registry order: the record's estimate columns.
ESTIMATES: tuple[str, ...] = tuple(dict.fromkeys(
    name for _, law in LAWS.values() for name in law.ESTIMATES))

__all__ = [
           "ESTIMATES",
           "LAWS",
           "Controller",
           "Output",
           "PDController",
           "PDParams",
           "Reference",
           "SarcController",
           "SarcParams",
]
