"""What every control law takes and returns."""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol


class Reference(NamedTuple):
    """Desired position, velocity and acceleration (rad, rad/s, rad/s^2)."""

    q: float
    v: float
    a: float


class Output(NamedTuple):
    """One control step's result: the command, the next state and what to log."""

    current: float
    state: Any
    e: float
    r: float
    rho: float
    saturated: bool
    stuck: bool


class Controller(Protocol):
    """A law with frozen parameters; ``step`` is pure: same inputs, same outputs.

    ``ESTIMATES`` names what ``estimates`` returns: the record's columns, the summary's keys
    and the telemetry's signals take these names as they are, so each is a C identifier
    ending in ``_hat``."""

    ESTIMATES: tuple[str, ...]

    def initial(self) -> Any: ...

    def step(self, state: Any, t: float, q: float, qdot: float, ref: Reference) -> Output: ...

    def estimates(self, state: Any) -> dict[str, float]: ...
