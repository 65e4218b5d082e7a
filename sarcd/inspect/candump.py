"""candump's log format (``candump -L``), written byte for byte as can-utils writes it.

A line is ``(SSSSSSSSSS.UUUUUU) IFACE ID#DATA``: the timestamp zero-padded to ten digits of
seconds and six of microseconds, a standard ID as three uppercase hex digits and an extended one
as eight, the data in uppercase hex with no separators, ``#R`` (and the length, if not 0) for a
remote frame, and error frames with CAN_ERR_FLAG in the ID (can-utils lib.c, sprint_canframe).
python-can's own writer adds `` R``/`` T`` after the frame, which candump -L does not; so this
module writes, and reads with line numbers in its errors, while python-can reads the rest.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import can

CAN_ERR_FLAG = 0x20000000
CAN_EFF_FLAG = 0x80000000


class LogFormatError(ValueError):
    def __init__(self, source: str, lineno: int, reason: str, line: str) -> None:
        self.source, self.lineno, self.reason = source, lineno, reason
        super().__init__(f"{source}:{lineno}: {reason}: {line.rstrip()[:80]!r}")


def format_line(msg: can.Message, channel: str | None = None) -> str:
    """One candump -L line for ``msg``, without the newline."""
    chan = channel or (msg.channel if isinstance(msg.channel, str) else None) or "can0"
    ts = max(0.0, msg.timestamp or 0.0)
    sec, usec = divmod(round(ts * 1e6), 1_000_000)
    head = f"({sec:010d}.{usec:06d}) {chan} "
    if msg.is_error_frame:
        return f"{head}{CAN_ERR_FLAG | msg.arbitration_id:08X}#{bytes(msg.data).hex().upper()}"
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_remote_frame:
        return f"{head}{ident}#R" + (f"{msg.dlc:X}" if msg.dlc else "")
    if msg.is_fd:
        flags = (1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0)
        return f"{head}{ident}##{flags:X}{bytes(msg.data).hex().upper()}"
    return f"{head}{ident}#{bytes(msg.data).hex().upper()}"


def parse_line(line: str, lineno: int = 0, source: str = "<line>") -> can.Message:
    """The frame on one candump -L line; LogFormatError names the line and what is wrong."""
    def bad(reason: str) -> LogFormatError:
        return LogFormatError(source, lineno, reason, line)

    parts = line.split()
    if len(parts) == 4 and parts[3] in ("R", "T"):  # python-can's writer marks direction
        parts = parts[:3]
    if len(parts) != 3:
        raise bad("expected '(timestamp) interface ID#DATA'")
    stamp, chan, frame = parts
    if not (stamp.startswith("(") and stamp.endswith(")")):
        raise bad("timestamp must be in parentheses")
    try:
        ts = float(stamp[1:-1])
    except ValueError:
        raise bad("timestamp is not a number") from None
    ident, sep, data = frame.partition("#")
    if not sep:
        raise bad("no '#' between ID and data")
    if len(ident) not in (3, 8) or not _is_hex(ident):
        raise bad("ID must be 3 or 8 hex digits")
    can_id = int(ident, 16)
    extended = len(ident) == 8
    if extended and can_id & CAN_ERR_FLAG:
        return can.Message(timestamp=ts, channel=chan, is_error_frame=True,
                           arbitration_id=can_id & 0x1FFFFFFF, data=_hex(data, bad))
    if extended and can_id > 0x1FFFFFFF:
        raise bad("extended ID above 29 bits")
    if data[:1] in ("R", "r"):
        dlc = int(data[1:], 16) if data[1:] and _is_hex(data[1:]) else 0
        if data[1:] and not _is_hex(data[1:]):
            raise bad("remote frame length must be one hex digit")
        return can.Message(timestamp=ts, channel=chan, arbitration_id=can_id,
                           is_extended_id=extended, is_remote_frame=True, dlc=dlc)
    fd = data.startswith("#")
    if fd:
        if len(data) < 2 or not _is_hex(data[1]):
            raise bad("CAN FD frame needs a flags digit after '##'")
        flags, data = int(data[1], 16), data[2:]
    payload = _hex(data, bad)
    if len(payload) > (64 if fd else 8):
        raise bad(f"{len(payload)} data bytes is too many")
    return can.Message(timestamp=ts, channel=chan, arbitration_id=can_id,
                       is_extended_id=extended, data=payload, is_fd=fd,
                       bitrate_switch=fd and bool(flags & 1),
                       error_state_indicator=fd and bool(flags & 2))


def _is_hex(s: str) -> bool:
    return bool(s) and all(c in "0123456789abcdefABCDEF" for c in s)


def _hex(data: str, bad) -> bytes:
    if len(data) % 2 or (data and not _is_hex(data)):
        raise bad("data must be an even number of hex digits")
    return bytes.fromhex(data)


def read_log(path: str | Path) -> Iterator[can.Message]:
    """Frames of a recorded log: candump -L text (``.log``, ``.candump``, ``.txt``) read here
    with line numbers in errors; every other format python-can knows (.asc, .blf, .trc, .csv,
    .mf4, ...) through ``can.LogReader``."""
    p = Path(path)
    if p.suffix.lower() in (".log", ".candump", ".txt", ""):
        with open(p, encoding="ascii", errors="replace") as fh:
            for lineno, line in enumerate(fh, 1):
                if line.strip():
                    yield parse_line(line, lineno, str(p))
        return
    try:
        reader = can.LogReader(str(p))
    except ValueError as exc:
        raise LogFormatError(str(p), 0, f"unknown log format: {exc}", "") from exc
    yield from reader
