"""A scripted bus for a link's cycle: frames arrive at set times on a clock that moves only
when asked to (and by 1 us each time it is read, as a real one does), so that freshness,
deadlines and the frames sent are judged exactly, with no threads and no wall clock."""

from __future__ import annotations

import can


class Timeline(can.BusABC):
    def __init__(self) -> None:
        super().__init__(channel="timeline")
        self.t = 0.0
        self.arrivals: list[tuple[float, can.Message]] = []
        self.sent: list[can.Message] = []

    def clock(self) -> float:
        self.t += 1e-6
        return self.t

    def put(self, t: float, can_id: int, data: bytes = b"", **flags: bool) -> None:
        """A frame that reaches the socket at ``t``, stamped so as the kernel does."""
        self.arrivals.append((t, can.Message(arbitration_id=can_id, data=data,
                                             is_extended_id=False, timestamp=t, **flags)))
        self.arrivals.sort(key=lambda a: a[0])

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # BusABC.recv would poll on until its wall-clock timeout: the whole receive is ours.
        # No timeout is a receive that waits for good on a silent drive: a cycle that hangs.
        assert timeout is not None, "a receive with no timeout"
        limit = self.t + timeout
        if self.arrivals and self.arrivals[0][0] <= limit:
            t, msg = self.arrivals.pop(0)
            self.t = max(self.t, t)
            return msg
        self.t = max(self.t, limit)
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False
