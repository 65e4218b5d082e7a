"""Traffic statistics of a frame stream: rates, period jitter, bus load, counter gaps.

The bus load counts each frame's exact length on the wire: the stuff bits are found by building
the frame's bit stream (SOF to the end of the CRC, where ISO 11898-1 stuffs after five equal
bits) with its real CRC-15, plus the unstuffed tail (CRC and ACK delimiters, ACK slot, 7-bit
EOF) and the 3-bit intermission.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from sarcd.inspect.decode import Decoded

TAIL_BITS = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, intermission


def _bits(value: int, n: int) -> list[int]:
    return [(value >> (n - 1 - k)) & 1 for k in range(n)]


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def frame_bits(msg: can.Message) -> int:
    """Bits on the wire for a classic CAN frame, stuff bits and intermission included."""
    dlc = min(msg.dlc, 8)
    data = b"" if msg.is_remote_frame else bytes(msg.data[:8])
    rtr = 1 if msg.is_remote_frame else 0
    if msg.is_extended_id:
        ident = msg.arbitration_id
        head = [0, *_bits(ident >> 18, 11), 1, 1, *_bits(ident & 0x3FFFF, 18), rtr, 0, 0]
    else:
        head = [0, *_bits(msg.arbitration_id, 11), rtr, 0, 0]
    stream = head + _bits(dlc, 4) + [b for byte in data for b in _bits(byte, 8)]
    stream += _bits(_crc15(stream), 15)
    return len(stream) + stuff_bits(stream) + TAIL_BITS


def worst_case_bits(length: int, extended: bool = False) -> int:
    """The longest a data frame of ``length`` bytes can be on the wire (every stuff bit)."""
    stuffed_part = (54 if extended else 34) + 8 * length  # SOF .. CRC
    return stuffed_part + (stuffed_part - 1) // 4 + TAIL_BITS


def stuff_bits(stream: list[int]) -> int:
    """Stuff bits a transmitter inserts into ``stream``: one after every five equal bits."""
    stuffed, run, last = 0, 0, None
    for b in stream:
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            stuffed += 1
            last, run = 1 - b, 1  # the stuff bit is the complement and starts a new run
    return stuffed


def _pct(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q)) if len(x) else None


@dataclass
class _Stream:
    times: list[float] = field(default_factory=list)
    bits: int = 0
    last_counter: int | None = None
    gaps: int = 0
    lost: int = 0


class TrafficStats:
    """Fed one decoded frame at a time; ``report`` summarises per message and for the bus."""

    def __init__(self, bitrate: int) -> None:
        self.bitrate = bitrate
        self.streams: dict[str, _Stream] = defaultdict(_Stream)
        self.first: float | None = None
        self.last: float | None = None
        self.errors: dict[str, int] = defaultdict(int)

    def add(self, d: Decoded) -> None:
        t = d.msg.timestamp
        self.first = t if self.first is None else min(self.first, t)
        self.last = t if self.last is None else max(self.last, t)
        key = f"0x{d.msg.arbitration_id:03X}" if d.name is None else f"{d.name}[{d.node}]"
        if d.error is not None:
            self.errors[d.error] += 1
        s = self.streams[key]
        s.times.append(t)
        s.bits += frame_bits(d.msg)
        if d.error is None and "Counter" in d.values:
            c = int(d.values["Counter"])
            if s.last_counter is not None:
                step = (c - s.last_counter) % 256
                if step != 1:
                    s.gaps += 1
                    s.lost += (step - 1) if step else 0
            s.last_counter = c

    def report(self) -> dict[str, Any]:
        span = (self.last - self.first) if self.first is not None else 0.0
        msgs: dict[str, Any] = {}
        total_bits = 0
        for key, s in sorted(self.streams.items()):
            total_bits += s.bits
            periods = np.diff(np.asarray(s.times))
            nominal = float(np.median(periods)) if len(periods) else None
            jitter = np.abs(periods - nominal) if nominal is not None else periods
            msgs[key] = {
                "count": len(s.times),
                "rate_hz": (len(s.times) - 1) / (s.times[-1] - s.times[0])
                if len(s.times) > 1 and s.times[-1] > s.times[0] else None,
                "period_ms_p50": nominal * 1e3 if nominal is not None else None,
                "jitter_us_p50": _scaled(_pct(jitter, 50)),
                "jitter_us_p99": _scaled(_pct(jitter, 99)),
                "bus_load_pct": 100.0 * s.bits / (span * self.bitrate) if span > 0 else None,
                "counter_gaps": s.gaps, "counter_lost": s.lost}
        return {"duration_s": span, "frames": sum(m["count"] for m in msgs.values()),
                "bitrate": self.bitrate,
                "bus_load_pct": 100.0 * total_bits / (span * self.bitrate) if span > 0 else None,
                "errors": dict(self.errors), "messages": msgs}


def _scaled(v: float | None) -> float | None:
    return None if v is None else v * 1e6
