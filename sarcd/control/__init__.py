"""Control laws: pure step functions, no clock, no I/O."""

from sarcd.control.base import Controller, Output, Reference
from sarcd.control.pd import PDController, PDParams
from sarcd.control.sarc import SarcController, SarcParams

__all__ = [
           "Controller",
           "Output",
           "PDController",
           "PDParams",
           "Reference",
           "SarcController",
           "SarcParams",
]
